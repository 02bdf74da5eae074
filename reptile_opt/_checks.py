"""Argument checks with torch.optim-style messages, shared by every public constructor."""

from __future__ import annotations

__all__ = ["check_choice", "check_count", "check_rate"]


def check_count(name: str, value: object) -> int:
    """An int ≥ 1 (bools refused): TypeError for the wrong type, ValueError below 1."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"Invalid {name}: {value!r} (expected an int)")
    if value < 1:
        raise ValueError(f"Invalid {name}: {value}")
    return value


def check_rate(name: str, value: object) -> float:
    """A real number ≥ 0 (NaN refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0.0:
        raise ValueError(f"Invalid {name}: {value}")
    return float(value)


def check_choice(name: str, value: object, choices: tuple) -> None:
    """One of ``choices``: ValueError naming them otherwise."""
    if value not in choices:
        raise ValueError(f"Invalid {name}: {value!r} (expected one of {choices})")
