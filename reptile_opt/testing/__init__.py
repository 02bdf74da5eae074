"""Helpers for property-testing meta-learning loops (needs ``hypothesis``)."""
