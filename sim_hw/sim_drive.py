"""The ``sim`` drive backend: the nonlinear plant in-process, one period per cycle.

``write(u)`` steps the plant by one period with ``u`` held (the hardware
applies the torque over the period); ``read()`` returns the plant's encoder
angles (noise and quantisation included), true drive velocities and applied
torques. A ``read()`` with no ``write()`` since the previous read lets one
period elapse with zero torque first (as the CAN master's own SYNC does),
except the very first read, which samples the plant as built. ``elapse(n)`` (skipped
deadlines) steps the plant ``n`` periods with the last command held, so the plant's time
stays the loop's wall time. Like the CiA 402 drives (``drives.command_timeout``), a command
is held for at most the command timeout: past it the drives quick-stop by themselves (zero
torque for the rest of the skipped periods, an EMCY event 0x8250 and FAULT, which the loop
stops on). The statusword is emulated (CiA 402 values of
:mod:`drivers.canopen402.state402`). No other fault comes from the backend itself.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from drivers.base import EV_EMCY, DriveSet, DriveWiring, Feedback
from drivers.canopen402.state402 import STATUSWORD, S402
from rtctrl.errors import DriveError

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig


class SimDriveSet(DriveSet):
    """``n`` simulated drives on one plant (``plant_factory()`` builds it at configure()): the
    :class:`sim_hw.plant.Plant` interface this backend reads, ``step(u)``,
    ``encoder_angles_into(out)``, ``drive_velocities_into(out)``, ``applied_torque`` and
    ``restart_disturbance()``.

    ``owned`` objects are ``close()``d at shutdown. RT-safe: ``read``, ``write``,
    ``quick_stop`` (see :class:`drivers.base.DriveSet`).
    """

    def __init__(self, plant_factory: Callable[[], Any], torque_limit: float, n: int = 4,
                 owned: Iterable[Any] = (), hold_periods: int | None = None) -> None:
        super().__init__(n, torque_limit)
        self._factory = plant_factory
        self._owned = tuple(owned)
        self.plant: Any = None
        self._zero = np.zeros(n)
        self._stepped = True     # the first read samples the plant as built
        #: periods a command is held at most (the drives' command timeout); None = for ever
        self.hold_periods = hold_periods
        self._held = 0           # periods the current command has been held
        self._enabled_once = False

    @classmethod
    def open(cls, settings: DrivesConfig, wiring: DriveWiring) -> SimDriveSet:
        """One simulated drive per ``settings.node_ids`` entry on ``wiring.plant_factory()``'s plant
        (required: :class:`DriveError` without it); ``wiring.bus`` / ``peer`` do not apply."""
        if wiring.plant_factory is None:
            raise DriveError("the sim drive backend needs a plant: DriveWiring.plant_factory is None")
        hold = max(1, int(settings.command_timeout / wiring.period + 1e-9)) if wiring.period > 0 else None
        return cls(wiring.plant_factory, wiring.torque_limit, n=len(settings.node_ids), owned=wiring.owned,
                   hold_periods=hold)

    def _status(self, state: S402) -> None:
        self.feedback.status[:] = STATUSWORD[state]

    def _configure(self) -> None:
        self.plant = self._factory()
        self._status(S402.SWITCH_ON_DISABLED)

    def _activate(self) -> None:
        if not self._enabled_once:            # the disturbance's time starts with the run (Plant.restart_disturbance)
            self._enabled_once = True
            self.plant.restart_disturbance()
        self._status(S402.OPERATION_ENABLED)

    def _deactivate(self) -> None:
        self._status(S402.READY_TO_SWITCH_ON)

    def _read(self) -> Feedback:
        plant, fb = self.plant, self.feedback
        if not self._stepped:
            plant.step(self._zero)
        self._stepped = False
        plant.encoder_angles_into(fb.angle)
        plant.drive_velocities_into(fb.velocity)
        fb.torque[:] = plant.applied_torque
        fb.t = self._clock()
        return fb

    def _write(self, torque: np.ndarray) -> None:
        self.plant.step(torque)
        self._stepped = True
        self._held = 1

    def _elapse(self, periods: int) -> None:
        limit = self.hold_periods
        hold = periods if limit is None else max(0, min(periods, limit - self._held))
        for _ in range(hold):                 # the last command held over the skipped periods
            self.plant.step(self._u)
        self._held += hold
        if hold < periods:                    # the drives' own command timeout: quick stop
            self._event(EV_EMCY, f"command timeout: no command for {self._held} periods; every drive "
                        "quick-stopped itself (EMCY 0x8250, drives.command_timeout)")
            self._enter_fault()
            for _ in range(periods - hold):
                self.plant.step(self._zero)

    def _quick_stop(self) -> None:
        self._status(S402.SWITCH_ON_DISABLED)   # quick stop option 2: stopped -> SWITCH ON DISABLED

    def _fault_reset(self) -> None:
        self._status(S402.SWITCH_ON_DISABLED)

    def _shutdown(self) -> None:
        self.plant = None
        for obj in self._owned:
            obj.close()
