"""The help queue: a robot whose detector alarmed holds and asks for a human; requests wait here until allocated.

A :class:`HelpRequest` carries what the allocation policies rank by (``terdagger.fleet.allocation``): the detector's
score at the alarm and its threshold (risk), whether a constraint was violated at the alarm (a jam, or the force
over the task's jam limit), and the policy's uncertainty (the residual ensemble's disagreement, else the base CVAE's
latent spread), plus context for the dashboard.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class HelpRequest:
    """One robot's call for help, raised at sim time ``t_s`` [s]."""

    robot: int
    t_s: float
    score: float  # the detector's score at the alarm (its units: N+Nm for the force detector)
    threshold: float  # the detector's threshold c, same units
    constraint: bool = False  # a constraint violation at the alarm: a jam or |F| over the task's jam force
    uncertainty: float = 0.0  # the residual ensemble's disagreement, else the base's latent spread [m]
    seq: int = 0  # arrival order, set by the queue
    context: dict = field(default_factory=dict, compare=False)  # seed, episode, step, ...

    @property
    def risk(self) -> float:
        """How far the score went over the threshold, ``max(0, e - c)`` (0 when it did not)."""
        return max(0.0, self.score - self.threshold)


class HelpQueue:
    """Pending help requests in arrival order; at most one per robot."""

    def __init__(self) -> None:
        self._items: dict[int, HelpRequest] = {}  # robot -> request, insertion-ordered
        self._seq = 0

    def push(self, request: HelpRequest) -> HelpRequest:
        """Add ``request`` (stamped with the next arrival number); a robot already waiting is an error."""
        if request.robot in self._items:
            raise ValueError(f"robot {request.robot} is already in the help queue")
        request = replace(request, seq=self._seq)
        self._seq += 1
        self._items[request.robot] = request
        return request

    def pop(self, robot: int) -> HelpRequest:
        """Take robot ``robot``'s request out of the queue (a human took it)."""
        try:
            return self._items.pop(robot)
        except KeyError:
            raise KeyError(f"robot {robot} is not in the help queue (waiting: {sorted(self._items)})") from None

    def pending(self) -> list[HelpRequest]:
        """The waiting requests, oldest first."""
        return list(self._items.values())

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, robot: object) -> bool:
        return robot in self._items

    def __iter__(self) -> Iterator[HelpRequest]:
        return iter(self.pending())
