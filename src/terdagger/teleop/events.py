"""What a person tells the cell: marks (start / end, success, failure, re-record, ready) and, from a teleoperation
device, a velocity command for the target pose.

Every input is a :class:`Person`: ``prompt(kind, text)`` tells the person what is expected next (the terminal
prints it; a scripted person reacts to it), ``poll()`` returns the marks that came in since the last poll (never
blocks), ``command()`` the device's normalised twist ``(6,)`` in ``[-1, 1]`` (``[vx, vy, vz, wx, wy, wz]``, base
frame; zeros for a device without axes). Like LeRobot's teleop events, marks end or redo an episode from the device
or the keyboard.

Prompt kinds: ``reset`` (put the socket back, then READY), ``takeover`` (MARK to start a correction), ``guide``
(MARK again to end it), ``demo`` (MARK to start a demonstration), ``outcome`` (SUCCESS, FAILURE or RERECORD),
``replay`` (READY before a taught demonstration is replayed), ``fault`` (the robot stopped on a fault: READY to
recover and go on, FAILURE to stop).
"""

from __future__ import annotations

import os
import select
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

MARK, SUCCESS, FAILURE, RERECORD, READY = "mark", "success", "failure", "rerecord", "ready"
EVENTS = (MARK, SUCCESS, FAILURE, RERECORD, READY)
PROMPTS = ("reset", "takeover", "guide", "demo", "outcome", "replay", "fault")

# keyboard teleoperation: key -> (axis, sign) of the normalised twist command
TELEOP_KEYS: Mapping[str, tuple[int, float]] = {
    "w": (0, 1.0), "x": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "e": (2, 1.0), "z": (2, -1.0),
    "i": (3, 1.0), "k": (3, -1.0), "j": (4, 1.0), "l": (4, -1.0), "u": (5, 1.0), "o": (5, -1.0),
}  # fmt: skip
MARK_KEYS = (" ", "b")
OUTCOME_KEYS: Mapping[str, str] = {"s": SUCCESS, "f": FAILURE, "r": RERECORD, "\n": READY, "\r": READY}


class Person(Protocol):
    def prompt(self, kind: str, text: str) -> None: ...

    def poll(self) -> list[str]: ...

    def command(self) -> np.ndarray: ...

    def close(self) -> None: ...


class KeyEvents:
    """Marks and keyboard teleoperation from a stream of characters (a terminal, a pedal that types a key).

    ``feed(chars, t)`` parses characters that arrived at host time ``t`` [s]: a mark key is MARK; s / f / r /
    Enter are SUCCESS / FAILURE / RERECORD / READY; a teleop key (w/x, a/d, e/z: +-x, +-y, +-z; i/k, j/l, u/o:
    +-rx, +-ry, +-rz) commands full speed on its axis for ``key_hold_s`` (a held key repeats faster than that in a
    terminal, so holding it moves steadily and releasing it stops within ``key_hold_s``).
    """

    def __init__(self, mark_keys: Sequence[str] = MARK_KEYS, key_hold_s: float = 0.15) -> None:
        self.mark_keys = tuple(mark_keys)
        self.key_hold_s = float(key_hold_s)
        self._events: deque[str] = deque()
        self._held_until = np.zeros(6)
        self._sign = np.zeros(6)

    def feed(self, chars: str, t: float | None = None) -> None:
        t = time.monotonic() if t is None else float(t)
        for ch in chars:
            if ch in self.mark_keys:
                self._events.append(MARK)
            elif ch.lower() in OUTCOME_KEYS:
                self._events.append(OUTCOME_KEYS[ch.lower()])
            elif ch.lower() in TELEOP_KEYS:
                axis, sign = TELEOP_KEYS[ch.lower()]
                self._sign[axis] = sign
                self._held_until[axis] = t + self.key_hold_s

    def poll(self) -> list[str]:
        out = list(self._events)
        self._events.clear()
        return out

    def command(self, t: float | None = None) -> np.ndarray:
        t = time.monotonic() if t is None else float(t)
        return np.where(self._held_until > t, self._sign, 0.0)


class KeyboardPerson:
    """The person at a terminal (no display needed): keys read from ``fd`` (default stdin) in cbreak mode,
    prompts written to ``out`` (default stderr). ``fd`` may be any terminal, e.g. a pty in tests."""

    def __init__(
        self, fd: int | None = None, out=None, mark_keys: Sequence[str] = MARK_KEYS, key_hold_s: float = 0.15
    ) -> None:
        import termios
        import tty

        self.fd = sys.stdin.fileno() if fd is None else int(fd)
        if not os.isatty(self.fd):
            raise OSError(
                "the keyboard input needs a terminal: standard input is not a TTY (run the command in a terminal, "
                "or set [inputs] marks in the cell config)"
            )
        self.out = out or sys.stderr
        self.keys = KeyEvents(mark_keys, key_hold_s)
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        self.prompts: list[tuple[str, str]] = []

    def _read(self) -> None:
        while select.select([self.fd], [], [], 0.0)[0]:
            data = os.read(self.fd, 256)
            if not data:
                return
            self.keys.feed(data.decode(errors="ignore"))

    def prompt(self, kind: str, text: str) -> None:
        self.prompts.append((kind, text))
        print(f"[{kind}] {text}", file=self.out, flush=True)

    def poll(self) -> list[str]:
        self._read()
        return self.keys.poll()

    def command(self) -> np.ndarray:
        self._read()
        return self.keys.command()

    def close(self) -> None:
        import termios

        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)


class ScriptedPerson:
    """A person who answers each prompt from a script (tests, dry runs): ``responses[kind]`` is a list of replies,
    one per prompt of that kind (the last one repeats); a reply is a sequence of ``(polls_to_wait, event)`` pairs,
    each event delivered that many polls after the previous one. ``commands`` (optional) gives the teleop twist per
    poll since the last prompt. Every prompt is kept in ``prompts``."""

    def __init__(
        self,
        responses: Mapping[str, Sequence[Sequence[tuple[int, str]]]],
        commands: Callable[[str, int], np.ndarray] | None = None,
    ) -> None:
        for kind, replies in responses.items():
            if kind not in PROMPTS:
                raise ValueError(f"unknown prompt kind {kind!r}; valid: {', '.join(PROMPTS)}")
            for reply in replies:
                for _, event in reply:
                    if event not in EVENTS:
                        raise ValueError(f"unknown event {event!r}; valid: {', '.join(EVENTS)}")
        self.responses = {k: [list(r) for r in v] for k, v in responses.items()}
        self._commands = commands
        self._count: dict[str, int] = {}
        self._pending: deque[tuple[int, str]] = deque()
        self._kind = ""
        self._polls = 0
        self._wait = 0
        self.prompts: list[tuple[str, str]] = []
        self.delivered: list[str] = []

    def prompt(self, kind: str, text: str) -> None:
        self.prompts.append((kind, text))
        replies = self.responses.get(kind)
        n = self._count.get(kind, 0)
        self._count[kind] = n + 1
        self._kind, self._polls = kind, 0
        self._pending = deque(replies[min(n, len(replies) - 1)] if replies else ())
        self._wait = self._pending[0][0] if self._pending else 0

    def poll(self) -> list[str]:
        self._polls += 1
        out = []
        while self._pending:
            if self._wait > 0:
                self._wait -= 1
                break
            out.append(self._pending.popleft()[1])
            if self._pending:
                self._wait = self._pending[0][0]
        self.delivered += out
        return out

    def command(self) -> np.ndarray:
        if self._commands is None:
            return np.zeros(6)
        return np.asarray(self._commands(self._kind, self._polls), dtype=np.float64).reshape(6)

    def close(self) -> None:
        pass


def import_pyspacemouse() -> Any:
    try:
        import pyspacemouse
    except ImportError as exc:
        raise OSError(
            f"the SpaceMouse input needs pyspacemouse (pip install 'terdagger[real]'; Debian libhidapi-hidraw0): {exc}"
        ) from None
    return pyspacemouse


class SpaceMousePerson:
    """A 3Dconnexion SpaceMouse (pyspacemouse 1.x over hidapi): its six axes are the twist command (a dead zone
    ``deadzone`` around rest, then rescaled to reach 1 at full deflection), its buttons are marks on press
    (``buttons[i]`` -> event, default left MARK, right SUCCESS). Keys for the other marks come from ``keys`` (a
    terminal) when given. ``reader`` is anything with ``read()`` returning a state with ``x, y, z, roll, pitch,
    yaw`` in [-1, 1] and ``buttons``; default: the first SpaceMouse found (``pyspacemouse.open()``)."""

    def __init__(
        self,
        reader: Any = None,
        keys: Person | None = None,
        buttons: Sequence[str] = (MARK, SUCCESS),
        deadzone: float = 0.1,
        out=None,
    ) -> None:
        if reader is None:
            sm = import_pyspacemouse()
            reader = sm.open()
            if not reader:
                raise OSError("no SpaceMouse found (is it plugged in, and is /dev/hidraw* readable?)")
        self.reader = reader
        self.keys = keys
        self.buttons = tuple(buttons)
        self.deadzone = float(deadzone)
        self.out = out or sys.stderr
        self._last_buttons: tuple[int, ...] = ()
        self._state: Any = None
        self.prompts: list[tuple[str, str]] = []

    def _read(self) -> None:
        self._state = self.reader.read()

    def prompt(self, kind: str, text: str) -> None:
        self.prompts.append((kind, text))
        if self.keys is not None:
            self.keys.prompt(kind, text)
        else:
            print(f"[{kind}] {text}", file=self.out, flush=True)

    def poll(self) -> list[str]:
        self._read()
        pressed = tuple(int(b) for b in getattr(self._state, "buttons", ()) or ())
        events = [
            self.buttons[i]
            for i, b in enumerate(pressed)
            if b and i < len(self.buttons) and not (i < len(self._last_buttons) and self._last_buttons[i])
        ]
        self._last_buttons = pressed
        if self.keys is not None:
            events += self.keys.poll()
        return events

    def command(self) -> np.ndarray:
        if self._state is None:
            self._read()
        s = self._state
        raw = np.array([s.x, s.y, s.z, s.roll, s.pitch, s.yaw], dtype=np.float64)
        return deadzone_scale(raw, self.deadzone)

    def close(self) -> None:
        close = getattr(self.reader, "close", None)
        if callable(close):
            close()
        if self.keys is not None:
            self.keys.close()


def deadzone_scale(raw: np.ndarray, deadzone: float) -> np.ndarray:
    """``sign(u) (|u| - d) / (1 - d)`` where ``|u| > d``, else 0; clipped to [-1, 1]."""
    u = np.clip(np.asarray(raw, dtype=np.float64), -1.0, 1.0)
    mag = np.maximum(np.abs(u) - deadzone, 0.0) / (1.0 - deadzone)
    return np.sign(u) * mag


def wait_for(wanted: Iterable[str], step: Callable[[], list[str]], timeout_steps: int) -> str | None:
    """Call ``step()`` (one 50 Hz step of holding, returning the marks that came in during it) until one of
    ``wanted`` arrives; returns it, or None after ``timeout_steps`` steps."""
    wanted = tuple(wanted)
    for _ in range(timeout_steps):
        for event in step():
            if event in wanted:
                return event
    return None
