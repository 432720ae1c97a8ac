"""The drive abstraction: lifecycle, feedback value type, the DriveSet template.

Lifecycle (``DriveState``)::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
                                   ^  ^                      |  |
                                   |  +----deactivate()------+  | detected fault
                                   |                            v
                     fault_reset() +----------------------- FAULT
    any state --shutdown()--> SHUTDOWN   (idempotent, final)

* ``read()`` is allowed in INACTIVE (feedback only), ACTIVE and FAULT;
* ``write()`` only in ACTIVE (else :class:`DriveStateError`);
* ``quick_stop()`` in any state: zero torque, drives quick-stopped; the set
  ends in FAULT if it was faulted or the stop itself failed, else INACTIVE;
* a fault the backend detects in ``read()`` (drive fault, EMCY, heartbeat
  loss, TPDO timeout, implausible encoder step) marks ``Feedback.fault``,
  appends an event and moves the set to FAULT in that same read.

Time: one period elapses per cycle. ``write(u)`` applies ``u`` over the
period that follows; a ``read()`` with no ``write()`` since the previous read
(INACTIVE, FAULT) first lets one period elapse with the current (zero)
command, so every read returns a fresh sample. The very first read differs
per backend: the sim backend samples the plant as built, the CAN master sends
its own SYNC (real drives cannot be sampled without one).
"""
from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from rtctrl.errors import DriveError, DriveStateError

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig

#: Event codes a backend appends to ``DriveSet.events``. The first four are
#: faults (the loop's supervisor stops on them); the others are information.
EV_FAULT = "fault"              # drive in FAULT / lost OPERATION ENABLED / implausible encoder step
EV_EMCY = "emcy"                # EMCY frame with a non-zero error code
EV_HEARTBEAT = "heartbeat_lost"  # no heartbeat within drives.heartbeat_consumer, or NMT state left OPERATIONAL
EV_TIMEOUT = "timeout"          # TPDO missing drives.tpdo_timeout_cycles consecutive cycles
EV_MISSED = "tpdo_missed"       # one drive's TPDO missing this cycle (first of a run of misses)
EV_STATE = "state"              # lifecycle transition
EV_QUICK_STOP = "quick_stop"    # quick_stop() issued
EV_INFO = "info"                # anything else worth recording (EMCY reset, late TPDO)


class DriveState(IntEnum):
    """Lifecycle state of a drive set."""

    UNCONFIGURED = 0
    INACTIVE = 1
    ACTIVE = 2
    FAULT = 3
    SHUTDOWN = 4


class Feedback:
    """One cycle's feedback of all drives; preallocated and overwritten by every read().

    Arrays (n = number of drives): ``angle`` (n,) rad, ``velocity`` (n,) rad/s,
    ``torque`` (n,) N m (actual), ``status`` (n,) uint16 CiA 402 statusword
    (real or emulated), ``fault`` (n,) bool, ``stale`` (n,) int = cycles since
    the drive's last fresh sample (0 = fresh); ``t`` s (time.monotonic of the read).
    """

    __slots__ = ("angle", "velocity", "torque", "status", "fault", "stale", "t")

    def __init__(self, n: int = 4) -> None:
        self.angle = np.zeros(n)
        self.velocity = np.zeros(n)
        self.torque = np.zeros(n)
        self.status = np.zeros(n, dtype=np.uint16)
        self.fault = np.zeros(n, dtype=bool)
        self.stale = np.zeros(n, dtype=np.int64)
        self.t = 0.0


@dataclass(frozen=True)
class DriveWiring:
    """What the composition root hands a backend besides its ``drives`` settings.

    ``period`` s is the control period (= SYNC period), ``torque_limit`` N m the
    command clip (robot.u_max). ``plant_factory()`` builds the simulated plant
    (sim backend, at configure()). ``bus`` is an open python-can bus to use instead
    of opening ``drives.interface/channel`` (not closed by the drive set). ``peer``
    is an in-process bus peer with ``poll()`` / ``stop()`` (inline emulated drives:
    stopped after configuration, polled right after each SYNC). ``owned`` objects
    are ``close()``d at shutdown.
    """

    period: float
    torque_limit: float
    plant_factory: Callable[[], Any] | None = None
    bus: Any = None
    peer: Any = None
    owned: tuple[Any, ...] = ()


class DriveSet(ABC):
    """A set of ``n`` torque drives with an explicit lifecycle (template methods).

    A backend is built by :meth:`open` (``drivers.open_drives`` picks the class
    by ``drives.backend``). Public methods check the lifecycle and call the
    backend's ``_configure``, ``_activate``, ``_deactivate``, ``_read``, ``_write``,
    ``_quick_stop``, ``_fault_reset``, ``_shutdown``. RT-safe: ``read``, ``write``,
    ``quick_stop``; the others are not.

    ``events`` is a bounded deque of ``(t, code, text)`` (codes ``EV_*``) the
    loop drains with ``popleft``; the oldest are dropped when it is full.
    """

    def __init__(self, n: int, torque_limit: float, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.n = n
        self.torque_limit = float(torque_limit)
        self.feedback = Feedback(n)
        self.events: deque[tuple[float, str, str]] = deque(maxlen=256)
        self._clock = clock
        self._state = DriveState.UNCONFIGURED
        self._u = np.zeros(n)

    @classmethod
    @abstractmethod
    def open(cls, settings: DrivesConfig, wiring: DriveWiring) -> DriveSet:
        """The UNCONFIGURED drive set of ``settings`` wired as ``wiring`` says (not RT)."""

    # ------------------------------------------------------------------ lifecycle
    @property
    def state(self) -> DriveState:
        """The lifecycle state (RT-safe)."""
        return self._state

    def configure(self) -> None:
        """UNCONFIGURED -> INACTIVE: open the bus / plant, set the drives up (not RT)."""
        self._require("configure", DriveState.UNCONFIGURED)
        self._configure()
        self._set_state(DriveState.INACTIVE)

    def activate(self) -> None:
        """INACTIVE -> ACTIVE: enable the drives (torque 0 until the first write; not RT)."""
        self._require("activate", DriveState.INACTIVE)
        self._activate()
        self._set_state(DriveState.ACTIVE)

    def deactivate(self) -> None:
        """ACTIVE -> INACTIVE: zero torque, drives disabled (not RT)."""
        self._require("deactivate", DriveState.ACTIVE)
        self._deactivate()
        self._set_state(DriveState.INACTIVE)

    def read(self) -> Feedback:
        """This cycle's feedback (RT-safe). Allowed in INACTIVE, ACTIVE, FAULT.

        A fault found here moves the set to FAULT before returning.
        """
        if self._state not in (DriveState.INACTIVE, DriveState.ACTIVE, DriveState.FAULT):
            raise DriveStateError(f"read() refused in state {self._state.name}")
        fb = self._read()
        if self._state != DriveState.FAULT and True in fb.fault.tolist():   # a few bools: cheaper than .any()
            self._enter_fault()
        return fb

    def write(self, torque: np.ndarray) -> None:
        """Command torques (n,) N m for the next period (RT-safe); clipped to +-torque_limit.

        Raises :class:`DriveStateError` unless ACTIVE, :class:`DriveError` for a NaN entry
        (refused before any frame or plant step: clipping would pass NaN through; an infinite
        entry is clipped to the limit like any other; nothing is held afterwards) and for
        anything but n torques in one dimension.
        """
        if self._state != DriveState.ACTIVE:
            raise DriveStateError(f"write() refused in state {self._state.name}: commands need ACTIVE")
        lim = self.torque_limit
        low = -lim
        # np.clip's values (NaN passes through, +-inf to the limit) on the n floats: two ufuncs with a
        # scalar bound and an out= cost several times the comparisons
        values = np.asarray(torque, dtype=float)
        if values.shape != (self.n,):
            raise DriveError(f"write() needs {self.n} torques in one dimension, got shape {values.shape}")
        clipped = [lim if v > lim else low if v < low else v for v in values.tolist()]
        if not math.isfinite(sum(clipped)):   # bounded by n lim once clipped: a NaN (or an absurd limit)
            self._u[:] = 0.0                  # nothing held: a skipped period after this gets zero torque
            raise DriveError(f"write() refused non-finite torque {values.tolist()} N m")
        u = self._u
        u[:] = clipped
        self._write(u)

    def elapse(self, periods: int) -> None:
        """``periods`` control periods passed without a cycle (the loop skipped deadlines). RT-safe.

        Real drives need nothing: time passes for them too, and they hold their last command
        (until their own command timeout). A simulated backend steps its plant through the
        same periods with the held command, so that its time stays the loop's wall time.
        """
        if periods > 0 and self._state == DriveState.ACTIVE:
            self._elapse(periods)

    def _elapse(self, periods: int) -> None:
        """Backend hook of :meth:`elapse` (default: nothing to do)."""

    def quick_stop(self) -> None:
        """Zero torque and quick-stop every drive, in any state (RT-safe).

        Takes effect with the next frames on the bus (CAN: quick-stop
        controlword + zero torque are sent at once and latched at the next SYNC).
        Ends in FAULT if the set was faulted, else INACTIVE; a no-op when
        UNCONFIGURED or SHUTDOWN. Where the backend's stop fails (e.g. the bus refuses
        a frame) the drives' state is unknown: the set enters FAULT (an ``EV_FAULT``
        event; no write until ``fault_reset()`` and ``activate()``) and the error propagates.
        """
        if self._state in (DriveState.UNCONFIGURED, DriveState.SHUTDOWN):
            return
        self._u[:] = 0.0
        try:
            self._quick_stop()
        except Exception as exc:
            self._event(EV_FAULT, f"quick stop failed ({type(exc).__name__}: {exc}): the drives' state is unknown")
            self._enter_fault()
            raise
        self.events.append((self._clock(), EV_QUICK_STOP, "quick stop on all drives"))
        if self._state != DriveState.FAULT:
            self._set_state(DriveState.INACTIVE)

    def fault_reset(self) -> None:
        """FAULT -> INACTIVE: reset the drives' faults and the detection state (not RT)."""
        self._require("fault_reset", DriveState.FAULT)
        self._fault_reset()
        self._set_state(DriveState.INACTIVE)

    def shutdown(self) -> None:
        """Release the bus / plant; idempotent, allowed in every state, final."""
        if self._state == DriveState.SHUTDOWN:
            return
        try:
            self._shutdown()        # also when UNCONFIGURED: a backend may own resources from __init__
        finally:
            self._set_state(DriveState.SHUTDOWN)

    def __enter__(self) -> DriveSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # ------------------------------------------------------------------ helpers
    def _require(self, what: str, state: DriveState) -> None:
        if self._state != state:
            raise DriveStateError(f"{what}() needs state {state.name}, drives are {self._state.name}")

    def _set_state(self, state: DriveState) -> None:
        if state != self._state:
            self.events.append((self._clock(), EV_STATE, f"{self._state.name} -> {state.name}"))
            self._state = state

    def _enter_fault(self) -> None:
        """Detected fault: the command buffer drops to zero torque at once, state FAULT."""
        self._u[:] = 0.0
        self._on_fault()
        self._set_state(DriveState.FAULT)

    def _on_fault(self) -> None:
        """Backend hook when a fault is detected (e.g. zero the pending RPDO torque)."""

    def _event(self, code: str, text: str) -> None:
        self.events.append((self._clock(), code, text))

    # ------------------------------------------------------------------ backend
    @abstractmethod
    def _configure(self) -> None: ...

    @abstractmethod
    def _activate(self) -> None: ...

    @abstractmethod
    def _deactivate(self) -> None: ...

    @abstractmethod
    def _read(self) -> Feedback: ...

    @abstractmethod
    def _write(self, torque: np.ndarray) -> None: ...

    @abstractmethod
    def _quick_stop(self) -> None: ...

    @abstractmethod
    def _fault_reset(self) -> None: ...

    @abstractmethod
    def _shutdown(self) -> None: ...
