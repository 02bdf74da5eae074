"""Single-image depth prediction recipes built on reptile_opt."""
