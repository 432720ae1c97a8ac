"""The typed seams of the loop (ground floor): what the runner needs of each part it drives.

The loop (:mod:`rtctrl.loop.runner`) is written against these protocols, not against
concrete classes, so that it imports neither the control laws nor the drive backends
nor the sidecar. The composition root (:mod:`rtctrl.assembly`) plugs real parts in:

============== ==================================================== ==============================
protocol       implemented by                                       real-time safe methods
============== ==================================================== ==============================
Clock          ``loop.clock.MonotonicClock``, ``SimulatedClock``    ``now``, ``wait_until``
DriveSet       ``drivers.base.DriveSet`` (sim, canopen402)          ``read``, ``write``, ``quick_stop``
Controller     ``control.base.Controller`` (every law)              ``update``
CommandSource  ``telemetry.sidecar.Sidecar``                        ``poll_command``, ``reply``
RecordSink     ``loop.sinks.ArraySink``, ``EventLog``,              ``push``, ``push_event``
               ``telemetry.sidecar.RingSink``
============== ==================================================== ==============================
"""
from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any, Callable, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from drivers.base import DriveState, Feedback


class Clock(Protocol):
    """Absolute time in s and a way to wait for it; ``simulated`` clocks never sleep (offline
    runs: the start-up gate has nothing to measure there)."""

    simulated: bool

    def now(self) -> float:
        """Current time (s). RT-safe."""
        ...

    def wait_until(self, t: float) -> float:
        """Return at or after time ``t`` (s) with the wake-up time. RT-safe."""
        ...


class DriveSet(Protocol):
    """The four drives with their lifecycle (see :class:`drivers.base.DriveSet`)."""

    @property
    def state(self) -> DriveState: ...

    #: pending drive events ``(t, code, text)``, drained by the supervisor
    events: deque[tuple[float, str, str]]

    def configure(self) -> None: ...

    def activate(self) -> None: ...

    def deactivate(self) -> None: ...

    def read(self) -> Feedback:
        """This cycle's feedback. RT-safe."""
        ...

    def write(self, torque: np.ndarray) -> None:
        """Command the four torques (N m). RT-safe."""
        ...

    def elapse(self, periods: int) -> None:
        """``periods`` periods passed without a cycle (skipped deadlines). RT-safe."""
        ...

    def quick_stop(self) -> None:
        """Stop every drive now. RT-safe; must not raise on a healthy bus."""
        ...

    def fault_reset(self) -> None: ...

    def shutdown(self) -> None: ...


class Controller(Protocol):
    """An online law: feedback -> four torques (see :class:`rtctrl.control.base.Controller`).

    The loop sets ``now`` (its clock) once and ``deadline`` (s, on that clock) every cycle:
    the time by which the command must be ready; an anytime law falls back to its cheap
    certified law when its solve would not finish by then.
    """

    kind: str
    deadline: float
    now: Callable[[], float]

    def reset(self, theta0: np.ndarray, t0: float) -> None:
        """Start the estimate at rest at the drive angles ``theta0`` (4,) rad. Not RT."""
        ...

    def update(self, k: int, fb: Any, rec: Any) -> np.ndarray:
        """One cycle at reference index ``k``; fills ``rec``'s controller fields. RT-safe."""
        ...

    def elapse(self, periods: int) -> None:
        """``periods`` periods passed without an update (skipped deadlines). RT-safe."""
        ...


class Command(Protocol):
    """One command taken from the mailbox."""

    @property
    def id(self) -> int: ...

    @property
    def verb(self) -> str: ...


class CommandSource(Protocol):
    """The loop's side of the command plane: a mailbox polled once per cycle. ``lost`` is
    True while the process serving it is gone (no remote stop can arrive), ``lost_since``
    the time (CLOCK_MONOTONIC s) it became so (None while not lost); ``heartbeat`` a count
    the serving process advances while it runs (unchanged: hung or gone); all plain reads,
    RT-safe."""

    lost: bool
    lost_since: float | None

    @property
    def heartbeat(self) -> int: ...

    def poll_command(self) -> Command | None:
        """The next waiting command, or None. RT-safe on the empty path."""
        ...

    def reply(self, cmd: Any, ok: bool, text: str) -> None:
        """Answer ``cmd`` (a command this source's :meth:`poll_command` returned) with one line.
        Rare; not on the empty path."""
        ...


@runtime_checkable
class RecordSink(Protocol):
    """Consumer of cycle records.

    ``push`` is RT-safe: it copies the record, never blocks and never waits
    for a consumer; when full it drops the record and counts it in
    ``dropped``. ``push_event`` carries rare events (safety stops, drive
    events, warnings): ``t`` s on the loop clock, ``kind`` a short word,
    ``text`` one human line, ``data`` a small JSON-ready dict or None.
    """

    @property
    def dropped(self) -> int:
        """Records dropped so far (the consumer fell behind)."""
        ...

    def push(self, rec: np.void) -> None: ...

    def push_event(self, t: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None: ...

    def close(self) -> None: ...
