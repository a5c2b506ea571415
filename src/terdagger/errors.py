"""User errors: what the ``terdagger`` command reports as one line on stderr with exit status 2.

A user error is a wrong option or input (a missing checkpoint or store, a bad value, a store of another task, a
checkpoint of another policy type), never a bug: an internal error keeps its traceback. The command catches the
classes of :func:`user_errors`, each a ``ValueError`` raised by the package for what its caller passed (plus
``FileNotFoundError``: a path that does not exist; and a real robot that cannot be reached, was lost or stopped on
a fault nothing recovered from, or a fleet's Ray actor that was lost: the machines' state, not the program's), and
nothing broader.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator
from contextlib import contextmanager


class UsageError(ValueError):
    """An option or input the user gave is wrong; the message says what was expected (and the valid choices)."""


# (module, class): the package's exceptions for a caller's bad input. A class whose module is not imported yet
# cannot have been raised, so ``user_errors`` imports nothing (``terdagger --help`` stays free of torch).
USER_ERROR_CLASSES = (
    ("terdagger.data.schema", "StoreError"),  # not an episode store, another task's, locked, malformed
    ("terdagger.policies.errors", "CheckpointError"),  # not a checkpoint; CheckpointMismatchError: another type
    ("terdagger.policies.config", "PolicyConfigError"),  # an unknown or invalid policy config field (--set)
    ("terdagger.seeds", "SealedSeedError"),  # sealed test seeds without --sealed
    ("terdagger.training.datasets", "DatasetError"),  # a store the policy type cannot train on
    ("terdagger.training.loop", "RunDirError"),  # a run directory that holds a run without --resume, ...
    ("terdagger.robots.franka", "RobotConnectionError"),  # a robot unreachable or lost (outside a cell session)
    ("terdagger.robots.franka", "RobotFaultError"),  # a robot stopped on a fault that nothing recovered from
    ("terdagger.fleet.remote", "ActorLostError"),  # a fleet's Ray actor died or failed to start (--backend ray)
)


def user_errors() -> tuple[type[BaseException], ...]:
    """The exception classes that are user errors, from the modules imported so far."""
    found: list[type[BaseException]] = [UsageError, FileNotFoundError]
    for module, name in USER_ERROR_CLASSES:
        if module in sys.modules:
            found.append(getattr(importlib.import_module(module), name))
    return tuple(found)


@contextmanager
def options_checked() -> Iterator[None]:
    """Around building a config from the user's options: its validation's ``ValueError`` is a :class:`UsageError`
    (a user error of its own class, e.g. ``PolicyConfigError``, stays what it is)."""
    try:
        yield
    except user_errors():
        raise
    except ValueError as exc:
        raise UsageError(one_line(exc)) from exc


def one_line(exc: BaseException) -> str:
    """The message of a user error on one line (a ``KeyError``'s without the quotes ``str`` adds)."""
    text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    return " ".join(str(text).split()) or type(exc).__name__


__all__ = ["UsageError", "USER_ERROR_CLASSES", "user_errors", "options_checked", "one_line"]
