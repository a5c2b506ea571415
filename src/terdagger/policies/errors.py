"""Errors raised by ``terdagger.policies`` (each message says what was expected)."""

from __future__ import annotations


class CheckpointError(ValueError):
    """The file is not a readable terdagger policy checkpoint of a schema this code understands."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint is valid but belongs to another policy type or configuration."""


class ObservationError(ValueError):
    """An observation is missing a key or has the wrong shape, dtype or non-finite values."""


class PolicyOutputError(RuntimeError):
    """A policy produced NaN or inf: the caller (the runtime) must stop the robot safely."""
