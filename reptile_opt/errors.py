"""Exceptions raised by reptile_opt."""

__all__ = ["NonFiniteError"]


class NonFiniteError(FloatingPointError):
    """A non-finite loss or weight reached the meta step.

    When it is raised the meta weights are untouched and the model has been put back on
    them, so training can go on from the last good meta-iteration (e.g. with a lower lr).
    """
