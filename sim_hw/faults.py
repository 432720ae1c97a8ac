"""Fault injection for the emulated CiA 402 drives (:mod:`sim_hw.emulated402`).

A :class:`FaultInjector` is handed to ``Emulated402Drives(faults=...)``; the
test (or benchmark) arms faults at any time, and they act from the next SYNC
the drives handle. Counts are in SYNCs (= control cycles).

* :meth:`drive_fault` - the drive enters FAULT REACTION ACTIVE (torque off),
  sends an EMCY (error code, error register), then FAULT at the next SYNC;
* :meth:`drop_tpdo` - the drive's TPDOs of the next ``count`` SYNCs are not sent;
* :meth:`delay_tpdo` - the TPDO of each of the next ``count`` SYNCs is held and
  sent at the following SYNC (before that SYNC's own frames), i.e. after the
  master's read of the cycle it belonged to;
* :meth:`silence` - the node (or, with ``node=None``, every node) transmits
  nothing at all - no TPDO, heartbeat, EMCY or SDO answer - for ``count``
  SYNCs (``None`` = until :meth:`clear`); it keeps receiving;
* :meth:`encoder_noise` - a burst of spikes added to the position actual value
  of the next ``count`` SYNCs: each spike is ``±amplitude (1 + |n|)`` rad with
  a random sign and ``n ~ N(0, 1)`` (seeded), so every spike is at least
  ``amplitude`` large.
"""
from __future__ import annotations

import numpy as np

from drivers.canopen402.protocol import EMCY_OVER_CURRENT, ERR_REG_CURRENT, ERR_REG_GENERIC

SEND, DROP, DELAY = 0, 1, 2
_ALL = 0  # key of a bus-wide silence


class FaultInjector:
    """Armed faults, consumed SYNC by SYNC by the emulated drives (thread-safe enough: plain dict ops)."""

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self._faults: dict[int, tuple[int, int]] = {}
        self._drop: dict[int, int] = {}
        self._delay: dict[int, int] = {}
        self._silent: dict[int, int | None] = {}
        self._noise: dict[int, list[float]] = {}      # node -> [amplitude, SYNCs left]

    # ------------------------------------------------------------------ arming
    def drive_fault(self, node: int, code: int = EMCY_OVER_CURRENT,
                    register: int = ERR_REG_GENERIC | ERR_REG_CURRENT) -> None:
        """Fault drive ``node`` (default: 0x2310 continuous over-current; register: generic + current)."""
        self._faults[node] = (code, register)

    def drop_tpdo(self, node: int, count: int = 1) -> None:
        """Do not send the TPDOs of ``node`` at its next ``count`` SYNCs."""
        self._drop[node] = count

    def delay_tpdo(self, node: int, count: int = 1) -> None:
        """Hold the TPDO of each of the next ``count`` SYNCs of ``node`` until the following SYNC."""
        self._delay[node] = count

    def silence(self, node: int | None = None, count: int | None = None) -> None:
        """``node`` (None = every node) transmits nothing for ``count`` SYNCs (None = until :meth:`clear`)."""
        self._silent[_ALL if node is None else node] = count

    def encoder_noise(self, node: int, amplitude: float, count: int) -> None:
        """Spikes of at least ``amplitude`` rad on the position of ``node`` for ``count`` SYNCs."""
        self._noise[node] = [float(amplitude), int(count)]

    def clear(self) -> None:
        """Disarm everything (a drive already in FAULT stays there until reset)."""
        for d in (self._faults, self._drop, self._delay, self._silent, self._noise):
            d.clear()

    # ------------------------------------------------------------------ drive side
    @property
    def idle(self) -> bool:
        """True when nothing is armed (the drives skip all other queries)."""
        return not (self._faults or self._drop or self._delay or self._silent or self._noise)

    def take_drive_fault(self, node: int) -> tuple[int, int] | None:
        """The armed (error code, error register) of ``node``, disarmed by this call; None if none."""
        return self._faults.pop(node, None)

    def is_silent(self, node: int) -> bool:
        """True while ``node`` (or the whole bus) is silenced."""
        return _ALL in self._silent or node in self._silent

    def tpdo_action(self, node: int) -> int:
        """SEND, DROP or DELAY for this SYNC's TPDOs of ``node`` (consumes one count; call once per SYNC)."""
        for table, action in ((self._drop, DROP), (self._delay, DELAY)):
            n = table.get(node)
            if n:
                if n <= 1:
                    del table[node]
                else:
                    table[node] = n - 1
                return action
        return SEND

    def encoder_offset(self, node: int) -> float:
        """This SYNC's spike (rad) on the position of ``node``; 0 without a burst."""
        burst = self._noise.get(node)
        if burst is None:
            return 0.0
        burst[1] -= 1
        if burst[1] <= 0:
            del self._noise[node]
        sign = 1.0 if self._rng.random() < 0.5 else -1.0
        return sign * burst[0] * (1.0 + abs(self._rng.standard_normal()))

    def end_sync(self) -> None:
        """Count down the silences after a SYNC."""
        for key, n in list(self._silent.items()):
            if n is not None:
                if n <= 1:
                    del self._silent[key]
                else:
                    self._silent[key] = n - 1
