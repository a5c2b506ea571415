"""Errors raised by ``terdagger.editing`` beyond its argument checks (each message says what went wrong)."""

from __future__ import annotations


class EditingError(ValueError):
    """The editing could not use what it was given: the message names the function and the reason."""
