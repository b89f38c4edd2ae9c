"""Errors a user can cause, reported by the command line as one line each."""

__all__ = ["InputError", "EmptyBandError"]


class InputError(ValueError):
    """Bad input data: the message names the array (and file, where known) and the problem."""


class EmptyBandError(InputError):
    """The narrow band of a frame has no simplices: the surface misses the grid."""
