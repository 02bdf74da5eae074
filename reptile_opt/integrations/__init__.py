"""Glue for the frameworks around the optimizer, one module each; each imports its framework
only when it is imported itself (``import reptile_opt`` stays torch and numpy only)."""
