"""Fault detection of the CiA 402 master as a pure function of one cycle's decoded samples.

:func:`detect` takes the per-drive state :class:`drivers.canopen402.codec.FeedbackDecoder`
decoded from the cycle's frames (:class:`~drivers.canopen402.codec.Samples`), the
drives already faulted and the limits, and returns what it found, in order; it
changes nothing (the master marks the faults, zeroes the command and records the
events). Checks, in this order:

1. the cycle's heartbeat / EMCY / bus-error frames in arrival order: an NMT state other than
   operational (``heartbeat_lost``), an EMCY with a non-zero error code or too short to read
   one (``emcy``, reported even for a drive already faulted), an EMCY error reset (``info``),
   the bus going off (``fault`` of every drive, drive index -1: the bus), another CAN error
   frame (``info``, spaced out by the decoder);
2. per drive: when its TPDO is fresh, an encoder step above
   ``max_velocity x period`` per period of the gap (``fault``, "encoder jump"), the
   statusword fault bit, or - while the drives are enabled - a state other than
   OPERATION ENABLED (``fault``); when it is missing, the first miss
   (``tpdo_missed``, information, naming the length of a frame of another length on its
   COB-ID) and ``tpdo_timeout_cycles`` consecutive misses (``timeout``); then no heartbeat for
   ``heartbeat_consumer`` (``heartbeat_lost``).

A drive faults once: after its first fault (before this cycle or earlier in this
cycle's checks) only EMCY frames are still reported for it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from drivers.base import EV_EMCY, EV_FAULT, EV_HEARTBEAT, EV_INFO, EV_MISSED, EV_TIMEOUT
from drivers.canopen402.codec import NOTICE_BUS_ERROR, NOTICE_BUS_OFF, NOTICE_EMCY_UNREADABLE, NOTICE_HEARTBEAT
from drivers.canopen402.protocol import EMCY_NAMES, NMT_OPERATIONAL
from drivers.canopen402.state402 import S402, is_fault, state_of

if TYPE_CHECKING:
    from drivers.canopen402.codec import Samples
    from drivers.settings import DrivesConfig


class Finding(NamedTuple):
    """One detection: drive index (-1: the bus, every drive), event code (``EV_*``), event text,
    whether it faults the drive(s)."""

    drive: int
    code: str
    text: str
    fault: bool


@dataclass(frozen=True)
class FaultLimits:
    """The detection limits of one drive set (from the ``drives`` settings and the period)."""

    node_ids: tuple[int, ...]
    period: float                  # s
    max_velocity: float            # rad/s
    tpdo_timeout_cycles: int
    heartbeat_consumer: float      # s
    max_step: float = field(init=False)   # rad: largest plausible encoder step in one period

    def __post_init__(self) -> None:
        object.__setattr__(self, "max_step", self.max_velocity * self.period)

    @classmethod
    def of(cls, settings: DrivesConfig, period: float) -> FaultLimits:
        """The limits of ``settings`` at control period ``period`` s."""
        return cls(tuple(settings.node_ids), float(period), settings.max_velocity, settings.tpdo_timeout_cycles,
                   settings.heartbeat_consumer)


def detect(samples: Samples, faulted: np.ndarray, now: float, enabled: bool, limits: FaultLimits) -> list[Finding]:
    """What this cycle's ``samples`` show (RT-safe; texts are formatted only for findings).

    ``faulted`` (n,) bool: drives already faulted; ``now`` s: time of the read (heartbeat age);
    ``enabled``: the drives are expected in OPERATION ENABLED.
    """
    found: list[Finding] = []
    down = faulted.tolist()
    ids = limits.node_ids
    for kind, i, value, extra in samples.notices:
        if kind == NOTICE_HEARTBEAT:
            if value != NMT_OPERATIONAL and not down[i]:
                down[i] = True
                found.append(Finding(i, EV_HEARTBEAT, f"node {ids[i]} NMT state {value} (not operational)", True))
        elif kind == NOTICE_BUS_OFF:
            text = f"CAN bus off (error frame class 0x{value:03X}): no frame reaches the drives"
            if all(down):
                found.append(Finding(-1, EV_INFO, text, False))          # the root cause, all the same
            else:
                down = [True] * len(ids)
                found.append(Finding(-1, EV_FAULT, text, True))
        elif kind == NOTICE_BUS_ERROR:
            found.append(Finding(-1, EV_INFO, f"CAN error frame 0x{value:03X} (data[1] 0x{extra:02X})", False))
        elif kind == NOTICE_EMCY_UNREADABLE:
            down[i] = True
            found.append(Finding(i, EV_EMCY, f"node {ids[i]} EMCY frame of {value} bytes: its error code is "
                                 "unreadable", True))
        elif value:
            down[i] = True
            name = EMCY_NAMES.get(value)
            found.append(Finding(i, EV_EMCY, f"node {ids[i]} EMCY error code 0x{value:04X} register 0x{extra:02X}"
                                 + (f" ({name})" if name else ""), True))
        else:
            found.append(Finding(i, EV_INFO, f"node {ids[i]} EMCY error reset", False))
    status, stale = samples.status.tolist(), samples.stale
    fresh, step, gap, seen = samples.fresh, samples.step, samples.gap, samples.hb_seen
    max_step, consumer = limits.max_step, limits.heartbeat_consumer
    for i in range(len(ids)):
        nid = ids[i]
        if fresh[i]:
            if abs(step[i]) > max_step * gap[i] and not down[i]:       # NaN step (no previous sample): False
                down[i] = True
                found.append(Finding(i, EV_FAULT, f"node {nid} encoder jump {step[i]:.4g} rad in one cycle "
                                     f"(drives.max_velocity={limits.max_velocity:g} rad/s)", True))
            if not down[i]:
                sw = status[i]
                if is_fault(sw):
                    down[i] = True
                    found.append(Finding(i, EV_FAULT, f"node {nid} in {state_of(sw).name} (statusword 0x{sw:04X})",
                                         True))
                elif enabled and state_of(sw) != S402.OPERATION_ENABLED:
                    down[i] = True
                    found.append(Finding(i, EV_FAULT, f"node {nid} left OPERATION ENABLED: {state_of(sw).name} "
                                         f"(statusword 0x{sw:04X})", True))
        else:
            missed = stale[i]
            if missed == 1:
                odd = samples.malformed[i]
                found.append(Finding(i, EV_MISSED, f"node {nid} TPDO missing" + (
                    f" (a frame of {odd} bytes on its COB-ID ignored)" if odd >= 0 else ""), False))
            if missed == limits.tpdo_timeout_cycles and not down[i]:
                down[i] = True
                found.append(Finding(i, EV_TIMEOUT, f"node {nid} TPDO missing {limits.tpdo_timeout_cycles} cycles "
                                     "(drives.tpdo_timeout_cycles)", True))
        if not down[i] and now - seen[i] > consumer:
            down[i] = True
            found.append(Finding(i, EV_HEARTBEAT, f"node {nid} no heartbeat for {now - seen[i]:.3g} s "
                                 f"(drives.heartbeat_consumer={consumer:g} s)", True))
    return found
