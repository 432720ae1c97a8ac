"""The cyclic codec of the CiA 402 master: RPDO1 + SYNC frames out; TPDO1, EMCY, heartbeat frames in.

No bus I/O here: the master sends what :class:`CommandFrames` packs and feeds
every received frame to :class:`FeedbackDecoder` (so both are testable with
bare ``can.Message`` objects). Frame layouts: :mod:`drivers.canopen402.objects`;
COB-IDs: :mod:`drivers.canopen402.protocol`.

All methods except the constructors are RT-safe: the outgoing frames are
preallocated and packed in place; decoding writes into preallocated arrays
(the decoder appends one small tuple per heartbeat / EMCY frame to
:attr:`Samples.notices`, one every ``drives.heartbeat_producer`` per drive).

Velocity: per drive, from the encoder counts of consecutive fresh samples, by
the second-order backward difference ``(3 th_k - 4 th_k-1 + th_k-2) / 2T`` (no
half-period lag, error O(T^2)); by the first-order difference over the gap
after a missed TPDO or with only one sample behind.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import can
import numpy as np

from drivers.base import Feedback
from drivers.canopen402 import objects as ob
from drivers.canopen402 import protocol as pr
from drivers.canopen402.state402 import CW_SHUTDOWN

#: kinds of a :attr:`Samples.notices` entry ``(kind, drive index, value, extra)``
NOTICE_HEARTBEAT = 0    # value = NMT state, extra = 0
NOTICE_EMCY = 1         # value = error code (0 = error reset), extra = error register
NOTICE_EMCY_UNREADABLE = 2   # an EMCY frame too short for its error code: value = its length, extra = 0
NOTICE_BUS_OFF = 3      # drive index -1 (the bus): value = error class, extra = 0
NOTICE_BUS_ERROR = 4    # drive index -1: value = error class (SocketCAN) or identifier, extra = data[1]

#: s between two :data:`NOTICE_BUS_ERROR` notices at most (a sick bus sends error frames by the thousand)
BUS_ERROR_SPACING = 1.0

#: bytes an EMCY frame needs for what the master reads of it: error code (2) and error register (1)
EMCY_MIN_LENGTH = 3

_TPDO = 2               # route of a TPDO1 frame (not a notice)
_TWO_PI = 2.0 * math.pi


def nmt_frame(command: int, node: int = pr.NMT_ALL_NODES) -> can.Message:
    """An NMT command frame (``node`` 0 = every node)."""
    return can.Message(arbitration_id=pr.COB_NMT, data=[command, node], is_extended_id=False)


class CommandFrames:
    """The master's cyclic output: RPDO1 (controlword, target torque, master cycle counter) of every drive
    and the SYNC frame.

    ``controlword`` and ``torque`` (raw: 1/1000 of the rated torque) are the
    per-drive values the next :meth:`pack` puts into the RPDOs. ``counter`` is the
    master cycle counter (object 0x2000, u8) of the frames packed last: every
    :meth:`pack` increments it (mod 256), so the drives see it change with every
    cycle the master really runs (liveness; ``drives.liveness_cycles``).
    """

    def __init__(self, node_ids: Sequence[int], *, rated_torque: float, sync_cob_id: int) -> None:
        self.n = len(node_ids)
        self.codec = ob.pdo_struct(ob.RPDO1_MAPPING)
        self.permille_per_nm = 1000.0 / rated_torque
        self.controlword = [CW_SHUTDOWN] * self.n
        self.torque = [0] * self.n
        self.counter = 0
        self.rpdo = [can.Message(arbitration_id=pr.COB_RPDO1 + nid, data=bytearray(self.codec.size),
                                 is_extended_id=False) for nid in node_ids]
        self.sync = can.Message(arbitration_id=sync_cob_id, data=b"", is_extended_id=False)

    def set_controlword(self, controlword: int) -> None:
        """The same controlword for every drive (RT-safe)."""
        cw = self.controlword
        for i in range(self.n):
            cw[i] = controlword

    def set_torque(self, torque: np.ndarray) -> None:
        """Target torques (n,) N m, rounded to the raw unit (RT-safe; the caller clips them)."""
        k, tq = self.permille_per_nm, self.torque
        for i, t in enumerate(torque.tolist()):
            tq[i] = round(t * k)

    def zero_torque(self) -> None:
        """Zero target torque for every drive (RT-safe)."""
        tq = self.torque
        for i in range(self.n):
            tq[i] = 0

    def pack(self) -> list[can.Message]:
        """The RPDO1 frames, packed with the current controlwords and torques and the next master cycle
        counter (RT-safe; reused buffers)."""
        pack, cw, tq = self.codec.pack_into, self.controlword, self.torque
        self.counter = counter = (self.counter + 1) & 0xFF
        for i, msg in enumerate(self.rpdo):
            pack(msg.data, 0, cw[i], tq[i], counter)
        return self.rpdo


class Samples:
    """Per-drive state decoded from one cycle's frames (preallocated, overwritten every cycle).

    ``status`` (n,) statusword and ``stale`` (n,) cycles since the last fresh
    sample are the arrays of the :class:`Feedback` the decoder fills. The
    lists: ``fresh`` TPDO received this cycle; ``step`` rad encoder step since
    the previous fresh sample (NaN: not fresh or no previous sample); ``gap``
    periods that step spans; ``hb_seen`` s time of the last heartbeat; ``malformed``
    the length of a frame on the drive's TPDO1 COB-ID that was not a TPDO1 (-1: none this
    cycle). ``notices`` holds this cycle's heartbeat / EMCY / bus-error frames in arrival
    order as ``(NOTICE_*, drive index, value, extra)``.
    """

    __slots__ = ("status", "stale", "fresh", "step", "gap", "hb_seen", "malformed", "notices")

    def __init__(self, fb: Feedback) -> None:
        n = len(fb.status)
        self.status = fb.status
        self.stale = fb.stale
        self.fresh = [False] * n
        self.step = [math.nan] * n
        self.gap = [1] * n
        self.hb_seen = [0.0] * n
        self.malformed = [-1] * n
        self.notices: list[tuple[int, int, int, int]] = []


class FeedbackDecoder:
    """Received frames -> ``fb`` (status, angle, torque, velocity, stale) and :attr:`samples`.

    Per cycle: :meth:`begin`, :meth:`decode` for every received frame, :meth:`end`.
    ``clock`` timestamps the heartbeats.
    """

    def __init__(self, node_ids: Sequence[int], fb: Feedback, *, counts_per_rev: int, rated_torque: float,
                 period: float, clock: Callable[[], float], error_classes: bool = False) -> None:
        self.n = len(node_ids)
        self.fb = fb
        self.samples = Samples(fb)
        self.codec = ob.pdo_struct(ob.TPDO1_MAPPING)
        self.rad_per_count = _TWO_PI / counts_per_rev
        self.nm_per_raw = rated_torque / 1000.0
        self.period = float(period)
        self._clock = clock
        self._route: dict[int, tuple[int, int]] = {}
        for i, nid in enumerate(node_ids):
            self._route[pr.COB_TPDO1 + nid] = (_TPDO, i)
            self._route[pr.COB_HEARTBEAT + nid] = (NOTICE_HEARTBEAT, i)
            self._route[pr.COB_EMCY + nid] = (NOTICE_EMCY, i)
        self._prev = [0.0] * self.n              # angle of the last fresh sample
        self._prev2 = [0.0] * self.n             # ... and of the one before
        self._history = [0] * self.n             # consecutive fresh samples before this one
        #: error frames carry SocketCAN's error class bits (python-can's socketcan interface); other
        #: interfaces' error frames have vendor-specific identifiers: information only, never bus-off
        self.error_classes = error_classes
        self._error_t = -math.inf                # when a bus error was noted last
        self._bus_off = False                    # bus-off noted (again only after reset(): a fault reset)

    def begin(self) -> None:
        """Start a cycle: no drive fresh, no notices (RT-safe)."""
        s = self.samples
        fresh, malformed = s.fresh, s.malformed
        for i in range(self.n):
            fresh[i] = False
            malformed[i] = -1
        s.notices.clear()

    def all_fresh(self) -> bool:
        """Every drive's TPDO of this cycle arrived (RT-safe)."""
        return all(self.samples.fresh)

    def decode(self, msg: can.Message) -> None:
        """One received frame (RT-safe). Only 11-bit data frames are CANopen's: a frame with an
        extended (29-bit) identifier or a remote request is ignored, whatever its identifier, as are
        frames of other COB-IDs. An error frame is the bus's: with SocketCAN's error classes
        (``error_classes``) bus-off is noted (:data:`NOTICE_BUS_OFF`, once until :meth:`reset`); any
        other error frame at most once per :data:`BUS_ERROR_SPACING` (:data:`NOTICE_BUS_ERROR`: a bus
        in trouble sends them by the thousand). A frame on a drive's COB-ID that is not of its
        kind's length is no sample: a TPDO1 of another length leaves the drive not fresh (its
        length noted in :attr:`Samples.malformed`), an EMCY too short to read is noted
        (:data:`NOTICE_EMCY_UNREADABLE`), an empty heartbeat is not counted as one."""
        if msg.is_error_frame:
            self._bus_error(msg.arbitration_id, msg.data)
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return
        route = self._route.get(msg.arbitration_id)
        if route is None:
            return
        kind, i = route
        data = msg.data
        if kind == _TPDO:
            if len(data) != self.codec.size:
                self.samples.malformed[i] = len(data)
                return
            sw, pos, tq = self.codec.unpack_from(data)
            fb = self.fb
            fb.status[i] = sw
            fb.angle[i] = pos * self.rad_per_count
            fb.torque[i] = tq * self.nm_per_raw
            self.samples.fresh[i] = True
        elif kind == NOTICE_HEARTBEAT:
            if data:
                self.samples.hb_seen[i] = self._clock()
                self.samples.notices.append((NOTICE_HEARTBEAT, i, data[0], 0))
        elif len(data) < EMCY_MIN_LENGTH:
            self.samples.notices.append((NOTICE_EMCY_UNREADABLE, i, len(data), 0))
        else:
            self.samples.notices.append((NOTICE_EMCY, i, data[0] | data[1] << 8, data[2]))

    def _bus_error(self, ident: int, data: bytes | bytearray) -> None:
        """An error frame of the CAN controller: bus-off always noted, the others spaced out."""
        notices = self.samples.notices
        if self.error_classes and ident & pr.CAN_ERR_BUSOFF and not self._bus_off:
            self._bus_off = True
            notices.append((NOTICE_BUS_OFF, -1, ident, 0))
            return
        now = self._clock()
        if now - self._error_t >= BUS_ERROR_SPACING:
            self._error_t = now
            notices.append((NOTICE_BUS_ERROR, -1, ident, data[1] if len(data) > 1 else 0))

    def end(self) -> None:
        """After the drain: staleness, encoder step and velocity of every drive (RT-safe)."""
        s, fb = self.samples, self.fb
        fresh, step, gap, stale = s.fresh, s.step, s.gap, s.stale
        prev, prev2, history, T = self._prev, self._prev2, self._history, self.period
        for i in range(self.n):
            if not fresh[i]:
                stale[i] += 1
                step[i] = math.nan
                continue
            missed = int(stale[i])
            stale[i] = 0
            angle = float(fb.angle[i])
            h, g = history[i], missed + 1
            if h >= 1:
                d = angle - prev[i]
                if h >= 2 and not missed:
                    fb.velocity[i] = (3.0 * angle - 4.0 * prev[i] + prev2[i]) / (2.0 * T)
                else:
                    fb.velocity[i] = d / (T * g)
                step[i] = d
            else:
                step[i] = math.nan
            gap[i] = g
            prev2[i] = prev[i]
            prev[i] = angle
            history[i] = 1 if missed else h + 1

    def reset(self, now: float) -> None:
        """Forget the sample history: no drive stale, every heartbeat seen at ``now`` (not RT)."""
        self.samples.stale[:] = 0
        for i in range(self.n):
            self._history[i] = 0
        self._error_t = -math.inf
        self._bus_off = False
        self.heartbeats_seen(now)

    def heartbeats_seen(self, now: float) -> None:
        """Count every drive's heartbeat as seen at ``now`` (start of supervision; RT-safe)."""
        hb = self.samples.hb_seen
        for i in range(self.n):
            hb[i] = now
