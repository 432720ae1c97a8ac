"""Emulated CiA 402 torque drives on a python-can bus, driving one shared plant.

:class:`Emulated402Drives` puts ``len(node_ids)`` CANopen devices on any
python-can channel (``interface="virtual"`` for tests and HIL)::

    plant = Plant(robot, plant_cfg, Ts, None, seed)
    with Emulated402Drives(plant, channel="hil0") as emu:   # boots the nodes
        emu.start()          # serve from a background thread ...
        ...                  # ... or call emu.poll() after every SYNC (inline, one thread),
                             # or emu.serve(stop_event) in the calling thread (rtctrl emulate)

Each device has the object dictionary of :mod:`drivers.canopen402.objects`
(SDO server and data store of ``canopen.LocalNode``), NMT slave (start, stop,
pre-operational, reset node / communication, boot-up), heartbeat producer
(0x1017), the CiA 402 power state machine (:mod:`drivers.canopen402.state402`),
mode of operation 10 (cyclic synchronous torque), SDO-configurable PDO
mapping and EMCY on faults. The cyclic frames (SYNC, RPDO, TPDO, heartbeat)
are handled here directly with ``struct`` - ``LocalNode``'s own PDO / NMT /
heartbeat machinery (dispatch through ``Network.notify``, one python-can
periodic task per heartbeat) is left out because it costs several times more
CPU per cycle: each ``LocalNode`` is associated (``associate_network``, its
public API) with a small network adapter that sends through the emulator,
subscribes nothing and gives its heartbeat producer a task that never sends.
COB-IDs and NMT codes: :mod:`drivers.canopen402.protocol`.

The cyclic methods (:meth:`Emulated402Drives.poll`, :meth:`~Emulated402Drives.handle`,
:meth:`~Emulated402Drives.on_sync`) do no I/O beyond the bus frames, take no lock
of their own and do not log, so the master may call ``poll()`` inside its cycle (inline
emulation); the SDO / NMT handling they dispatch to is configuration-time work.

Timing (one SYNC = one control period, the same as the ``sim`` backend)::

    master cycle k:   read() ... compute ... write(u_k): RPDO(u_k) x n, then SYNC_k
    drives on SYNC_k: latch the RPDOs received since SYNC_{k-1} (controlword,
                      target torque); apply the controlword to the 402 state
                      machine; step the plant ONCE by one period with u_k
                      (zero for drives not in OPERATION ENABLED / mode 10);
                      send TPDOs with the state at the end of the period
    master cycle k+1: read() receives the TPDOs = state x_{k+1}

So the torque written in cycle k is applied during period k, and the
feedback read in cycle k+1 is the state at the end of period k.

A controlword written by SDO (0x6040) takes effect at once, without SYNC, as on
real drives (canopen's ``BaseNode402`` can enable a drive by SDO alone); the
statusword an SDO upload returns follows at once too. The automatic
transitions (14 at the end of a fault reaction, 12 after a quick stop with
0x605A in 1..4) take place at the drive's next internal cycle: the next SYNC,
or, without SYNC, one communication cycle period 0x1006 (1 ms when 0) later on
the drive's own clock.

Self-protection (CiA 301 / 402; objects in :mod:`drivers.canopen402.objects`),
on the drives' own ``clock``: while OPERATION ENABLED and NMT operational, a
drive whose RPDO1 event timer 0x1400 sub 5 is set and that has received an
RPDO1 since NMT start watches the time since its last RPDO1 and its last
SYNC. When either reaches the event timer it reacts as the abort connection
option code 0x6007 says (3 = quick stop -> SWITCH ON DISABLED with 0x605A = 2;
1 = fault; 2 = disable voltage; 0 = none), the torque is off at once, and it
sends EMCY 0x8250 (RPDO timeout; also when both stopped) or 0x8100 (SYNC
timeout while its RPDOs still arrive), error register 0x11. With the master
cycle counter 0x2000 mapped into an RPDO and a liveness limit 0x2001 = n > 0, n
consecutive SYNCs in OPERATION ENABLED whose RPDOs did not change the counter
(or brought none) cause the same reaction with EMCY 0xFF01. Every reaction is
also appended to :attr:`Emulated402Drives.reactions`. The supervision error is
cleared (EMCY error reset) by the next shutdown command (transition 2).

Where the timers are checked: the serving thread (:meth:`Emulated402Drives.start`)
wakes at the next deadline by itself, so a drive reacts within a fraction of a
millisecond of its timeout whatever the master does. The deadlines run from the
moment an RPDO1 / SYNC reached the drive, not from when the Python thread got round
to it: on the interfaces whose receive timestamps are on the wall clock
(:data:`WALL_CLOCK_STAMPS`; the kernel's for socketcan and udp_multicast) and with
the real clock, a frame's arrival on the own clock is ``clock() - (time.time() -
msg.timestamp)``, as a real drive stamps a frame in its receive interrupt. (Measured
before: the thread handled the last frames 0.2-1.5 ms after they arrived - a burst of
RPDOs and their own looped-back TPDOs queued behind one another, garbage collections of
the older generations of 1-30 ms - and the reaction came that much after the timeout.) Inline emulation
(:meth:`~Emulated402Drives.poll`) checks them only when the master polls - right
after its own SYNC - so a stalled inline master also stalls its drives'
supervision: the RPDO timeout can fire only in thread mode or in a process of
its own (``rtctrl emulate``). The plant advances one period per SYNC: while the
master is silent the emulated robot does not move.

Faults come from a :class:`sim_hw.faults.FaultInjector` (``faults=``).
"""
from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Callable, Iterable, cast

import can
import numpy as np
from canopen import LocalNode, Network
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drivers.canopen402 import objects as ob
from drivers.canopen402 import protocol as pr
from drivers.canopen402.setup import bus_options
from drivers.canopen402.state402 import QS_OPTIONS_TO_DISABLED, STATUSWORD, S402, device_transition
from rtctrl.errors import DriveError
from sim_hw.faults import DELAY, DROP, SEND, FaultInjector

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig

_EMCY = struct.Struct("<HBH3x")       # error code, error register, statusword after the reaction
_TWO_PI = 2.0 * math.pi
_ERR_REG_PDO_LENGTH = pr.ERR_REG_GENERIC | pr.ERR_REG_COMMUNICATION
_ERR_REG_SUPERVISION = pr.ERR_REG_GENERIC | pr.ERR_REG_COMMUNICATION
_TICK = 0.01                          # s: longest wait of the serving thread between two timer checks
_IDLE_GAP = 0.001                     # s: serve() calls its idle hook only when no timer is due sooner
_INTERNAL_CYCLE = 0.001               # s: internal cycle of a drive without cycle period 0x1006
_MAX_FRAME_AGE = 0.05                 # s: an older receive timestamp (or one in the future) is taken for a
#                                       wall-clock step, not a queued frame (measured queueing: < 10 ms): the
#                                       frame counts as arriving now, so a step cannot fire a deadline early
#: python-can interfaces whose ``Message.timestamp`` of a received frame is on the wall clock (time.time()):
#: socketcan and udp_multicast take the kernel's receive timestamp, virtual the sender's time.time().
WALL_CLOCK_STAMPS = frozenset({"socketcan", "udp_multicast", "virtual"})
#: the error codes of the self-protection reactions
_SUPERVISION_CODES = (pr.EMCY_RPDO_TIMEOUT, pr.EMCY_COMMUNICATION, pr.EMCY_LIVENESS)


class _NoTask:
    """A periodic task that never sends (see :class:`_Tx`)."""

    def stop(self) -> None:
        pass

    def update(self, data: Any) -> None:
        pass


class _Tx:
    """The network ``LocalNode`` is associated with (``LocalNode.associate_network``).

    ``send_message`` goes out through the emulator (muted while the node is
    silenced). ``subscribe`` does nothing: :meth:`Emulated402Drives.handle`
    dispatches the frames itself. ``send_periodic`` returns a task that never
    sends: the heartbeat is produced by the emulator's cyclic code, so
    ``LocalNode``'s own producer (a python-can periodic task its NMT slave starts
    on a write to 0x1017) stays off.
    """

    def __init__(self, owner: "Emulated402Drives", node_id: int) -> None:
        self._owner = owner
        self._node_id = node_id

    def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
        self._owner._send(self._node_id, can_id, bytes(data))

    def send_periodic(self, can_id: int, data: Any, period: float, remote: bool = False) -> _NoTask:
        return _NoTask()

    def subscribe(self, can_id: int, callback: Callable[..., None]) -> None:
        pass


class _Pdo:
    """One PDO of one device as the cyclic path uses it."""

    __slots__ = ("cob_id", "enabled", "trans_type", "codec", "fields", "countdown", "latched", "msg")

    def __init__(self) -> None:
        self.cob_id = 0
        self.enabled = False
        self.trans_type = 1
        self.codec = struct.Struct("<")
        self.fields: tuple[int, ...] = ()
        self.countdown = 1
        self.latched: bytes | None = None
        self.msg = can.Message(is_extended_id=False)    # the TPDO frame, rebuilt by EmulatedDrive.reload()


class EmulatedDrive:
    """Device-side state of one CiA 402 node (``index`` = its drive in the plant)."""

    def __init__(self, owner: "Emulated402Drives", node_id: int, index: int, od_kwargs: dict) -> None:
        self.node_id = node_id
        self.serial = node_id                 # serial number 0x1018 sub 4
        self.index = index
        self._owner = owner
        self._od_kwargs = od_kwargs
        self.rpdo = [_Pdo() for _ in range(ob.N_PDO)]
        self.tpdo = [_Pdo() for _ in range(ob.N_PDO)]
        self.held: list[can.Message] = []     # TPDOs delayed to the next SYNC
        self.next_hb = 0.0                    # time of the next heartbeat (s, on the owner's clock)
        self.hb_msg = can.Message(arbitration_id=pr.COB_HEARTBEAT + node_id, data=[pr.NMT_BOOT_UP],
                                  is_extended_id=False)
        self.emcy_msg = can.Message(arbitration_id=pr.COB_EMCY + node_id, data=bytes(8), is_extended_id=False)
        self.reset_application()

    # ------------------------------------------------------------------ OD / reset
    def reset_application(self) -> None:
        """Power-on / NMT reset node: a fresh object dictionary, 402 state SWITCH ON DISABLED."""
        self.local = LocalNode(self.node_id, ob.build_od(self.node_id, serial=self.serial, **self._od_kwargs))
        # _Tx provides the part of canopen.Network that LocalNode uses (send_message, send_periodic, subscribe)
        self.local.associate_network(cast(Network, _Tx(self._owner, self.node_id)))
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self.state = S402.SWITCH_ON_DISABLED        # transitions 0, 1 at power-up
        self.controlword = self.prev_cw = 0
        self.target = 0
        self.mode = self.mode_display = ob.MODE_NONE
        self.error_code = self.error_register = pr.EMCY_NO_ERROR
        self.position = self.velocity = self.torque_raw = 0
        self.statusword = STATUSWORD[self.state]
        self.t_state = self._owner._clock()         # when the current 402 state was entered (own clock)
        self.counter = 0                            # master cycle counter 0x2000, as last latched
        self.counter_fresh = False                  # the last SYNC latched a changed counter
        self.stale_syncs = 0                        # consecutive SYNCs in OE with an unchanged counter
        self.reset_communication()

    def reset_communication(self) -> None:
        """NMT reset communication: communication objects (0x1000-0x1FFF) back to defaults."""
        store = self.local.data_store
        for index in [i for i in store if i in ob.COMMUNICATION_AREA]:
            del store[index]
        self.nmt = pr.NMT_PRE_OPERATIONAL
        self.disarm()
        self.pdo_dirty = True
        self.reload()

    def disarm(self) -> None:
        """Deadline monitoring off until the next RPDO1 (NMT start, reset, after a reaction)."""
        self.t_rpdo: float | None = None            # last RPDO1 (own clock); None = monitoring not armed
        self.t_sync: float | None = None            # last SYNC since monitoring was armed

    def _obj(self, index: int, sub: int = 0) -> Any:
        obj = self.local.object_dictionary[index]
        return obj[sub] if not isinstance(obj, ODVariable) else obj

    def _u32(self, index: int, sub: int = 0) -> int:
        """Current value of an object (any integer type, despite the name)."""
        return self._obj(index, sub).decode_raw(self.local.get_data(index, sub))

    def reload(self) -> None:
        """Re-read the parameters the cyclic path caches (after SDO writes or direct data-store edits)."""
        self.hb_period = self._u32(ob.HEARTBEAT_TIME) / 1000.0
        self.sync_cob = self._u32(ob.COB_ID_SYNC) & pr.COB_ID_MASK
        self.rated = self._u32(ob.RATED_TORQUE) / 1000.0
        self.max_torque = self._u32(ob.MAX_TORQUE)
        cpr = self._u32(ob.ENCODER_RESOLUTION, 1) / max(self._u32(ob.ENCODER_RESOLUTION, 2), 1)
        self.counts_per_rad = cpr / _TWO_PI
        self.qs_option = self._u32(ob.QUICK_STOP_OPTION)
        self.abort_option = self._u32(ob.ABORT_CONNECTION)
        period = self._u32(ob.CYCLE_PERIOD) / 1e6
        self.internal_cycle = period if period > 0.0 else _INTERNAL_CYCLE
        self.command_timeout = self._u32(ob.RPDO_COMM, ob.PDO_EVENT_TIMER) / 1000.0   # RPDO1 event timer
        self.liveness_limit = self._u32(ob.LIVENESS_LIMIT)
        for kind, pdos in ((ob.RPDO_COMM, self.rpdo), (ob.TPDO_COMM, self.tpdo)):
            for i, pdo in enumerate(pdos):
                cob = self._u32(kind + i, 1)
                pdo.cob_id = cob & pr.COB_ID_MASK
                pdo.enabled = not cob & pr.PDO_DISABLED
                pdo.trans_type = self._u32(kind + i, 2)
                pdo.countdown = max(pdo.trans_type, 1)
                table = kind + ob.PDO_MAP_OFFSET + i
                mapping = tuple(self._entry(table, s) for s in range(1, self._u32(table, 0) + 1))
                pdo.codec = ob.pdo_struct(mapping)
                pdo.fields = tuple(m[0] for m in mapping)
                pdo.latched = None
                pdo.msg = can.Message(arbitration_id=pdo.cob_id, data=bytearray(pdo.codec.size),
                                      is_extended_id=False)
        self.counter_mapped = any(ob.MASTER_COUNTER in p.fields for p in self.rpdo if p.enabled)
        self.pdo_dirty = False
        self._owner._index_cob_ids()

    def _entry(self, index: int, sub: int) -> tuple[int, int, int]:
        return ob.split_map_entry(self._u32(index, sub))

    # ------------------------------------------------------------------ SDO callbacks
    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        return {ob.STATUSWORD: self.statusword, ob.CONTROLWORD: self.controlword,
                ob.POSITION_ACTUAL: self.position, ob.VELOCITY_ACTUAL: self.velocity,
                ob.TORQUE_ACTUAL: self.torque_raw, ob.TARGET_TORQUE: self.target,
                ob.MODE: self.mode, ob.MODE_DISPLAY: self.mode_display, ob.MASTER_COUNTER: self.counter,
                ob.ERROR_CODE: self.error_code, ob.ERROR_REGISTER: self.error_register}.get(index)

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        if index in (ob.RPDO_MAP, ob.RPDO_MAP + 1, ob.TPDO_MAP, ob.TPDO_MAP + 1):
            allowed = ob.RPDO_MAPPABLE if index < ob.TPDO_MAP else ob.TPDO_MAPPABLE
            if subindex == 0:
                entries = [self._entry(index, s) for s in range(1, value + 1)]
                if sum(e[2] for e in entries) > pr.PDO_MAX_BITS:
                    raise SdoAbortedError(pr.ABORT_PDO_LENGTH)
            elif value:
                obj, sub, bits = ob.split_map_entry(value)
                if obj not in allowed or obj not in self.local.object_dictionary \
                        or len(self._obj(obj, sub)) != bits:
                    raise SdoAbortedError(pr.ABORT_NOT_MAPPABLE)
        elif index in (ob.RPDO_COMM, ob.RPDO_COMM + 1, ob.TPDO_COMM, ob.TPDO_COMM + 1):
            if subindex == 2 and value > pr.TRANS_SYNC_MAX:
                raise SdoAbortedError(pr.ABORT_VALUE_RANGE)  # only synchronous PDOs
        elif index == ob.CONTROLWORD:
            self.command(value, self._owner._clock())     # at once, without SYNC (as real drives)
        elif index == ob.TARGET_TORQUE:
            self.target = value
        elif index == ob.MODE:
            self.set_mode(value)
        elif index == ob.MASTER_COUNTER:
            self.counter_fresh = self.counter_fresh or value != self.counter
            self.counter = value
        if index in ob.COMMUNICATION_AREA or index in (ob.RATED_TORQUE, ob.MAX_TORQUE, ob.ENCODER_RESOLUTION,
                                                  ob.QUICK_STOP_OPTION, ob.ABORT_CONNECTION, ob.LIVENESS_LIMIT):
            self.pdo_dirty = True          # applied by reload() after the store (callbacks run first)

    def set_mode(self, mode: int) -> None:
        """Modes of operation 0x6060; the display 0x6061 follows for the supported modes (0, 10)."""
        self.mode = mode
        self.mode_display = mode if mode in (ob.MODE_NONE, ob.MODE_CST) else self.mode_display

    # ------------------------------------------------------------------ cyclic
    def latch(self) -> None:
        """SYNC: apply the RPDOs received since the previous SYNC (the controlword follows in
        :meth:`advance_state`); notes whether they changed the master cycle counter."""
        self.counter_fresh = False
        for pdo in self.rpdo:
            data = pdo.latched
            if data is None:
                continue
            pdo.latched = None
            for index, value in zip(pdo.fields, pdo.codec.unpack_from(data)):
                if index == ob.CONTROLWORD:
                    self.controlword = value
                elif index == ob.TARGET_TORQUE:
                    self.target = value
                elif index == ob.MASTER_COUNTER:
                    if value != self.counter:
                        self.counter_fresh = True
                    self.counter = value
                else:
                    self.set_mode(value)

    def _set_state(self, new: S402, now: float) -> None:
        """Enter ``new``; leaving FAULT (15) or, after a supervision error, SWITCH ON DISABLED by a
        shutdown command (2) clears the error with an EMCY error reset."""
        old = self.state
        if new == old:
            return
        self.state = new
        self.statusword = STATUSWORD[new]
        self.t_state = now
        self.stale_syncs = 0
        if old == S402.FAULT or (self.error_code and old == S402.SWITCH_ON_DISABLED
                                 and new == S402.READY_TO_SWITCH_ON):
            self.error_code = self.error_register = pr.EMCY_NO_ERROR
            self.emcy(pr.EMCY_NO_ERROR, 0)

    def automatic(self, now: float) -> None:
        """The automatic transitions that end a transient state (at the drive's next internal cycle)."""
        if self.state == S402.FAULT_REACTION_ACTIVE:
            self._set_state(S402.FAULT, now)                          # 14
        elif self.state == S402.QUICK_STOP_ACTIVE and self.qs_option in QS_OPTIONS_TO_DISABLED:
            self._set_state(S402.SWITCH_ON_DISABLED, now)             # 12 (stopped: torque is off)

    def command(self, controlword: int, now: float) -> None:
        """Apply ``controlword`` to the 402 state machine now (SDO write, or the SYNC's latched RPDO)."""
        self.controlword = controlword
        new = device_transition(self.state, controlword, self.prev_cw)
        self.prev_cw = controlword
        self._set_state(new, now)

    def advance_state(self, now: float) -> None:
        """SYNC: automatic transitions of the previous SYNC's state, then the controlword's transition."""
        self.automatic(now)
        self.command(self.controlword, now)

    def emcy(self, code: int, register: int) -> None:
        """Send an EMCY frame (error code, error register, the current statusword)."""
        self._owner._send(self.node_id, self.emcy_msg.arbitration_id, _EMCY.pack(code, register, self.statusword))

    def fault(self, code: int, register: int, now: float) -> None:
        """Transition 13: fault reaction (torque off), EMCY."""
        self._set_state(S402.FAULT_REACTION_ACTIVE, now)
        self.error_code, self.error_register = code, register
        self.emcy(code, register)

    # ------------------------------------------------------------------ self-protection (own clock)
    def abort_connection(self, code: int, now: float, text: str) -> None:
        """The reaction of abort connection option code 0x6007 to a communication failure: state change,
        torque off at once, EMCY ``code``; monitoring disarmed until the next RPDO1."""
        option = self.abort_option
        if option == pr.ABORT_FAULT:
            self._set_state(S402.FAULT_REACTION_ACTIVE, now)          # 13, then FAULT at the next internal cycle
        elif option == pr.ABORT_DISABLE_VOLTAGE:
            self._set_state(S402.SWITCH_ON_DISABLED, now)
        elif option == pr.ABORT_QUICK_STOP:
            self._set_state(S402.QUICK_STOP_ACTIVE, now)              # 11
            if self.qs_option in QS_OPTIONS_TO_DISABLED:              # torque mode: the stop is immediate (12)
                self._set_state(S402.SWITCH_ON_DISABLED, now)
        if self.state != S402.OPERATION_ENABLED:
            self.torque_raw = 0
        self.error_code, self.error_register = code, _ERR_REG_SUPERVISION
        self.disarm()
        self.emcy(code, _ERR_REG_SUPERVISION)
        owner = self._owner
        owner.reactions.append((now, self.node_id, code, f"{text} -> {self.state.name}"))
        owner.reaction_count += 1

    def supervise(self, now: float) -> None:
        """Own-clock checks: the RPDO1 / SYNC deadlines in OPERATION ENABLED, the end of a transient state."""
        state = self.state
        if state == S402.OPERATION_ENABLED:
            timeout, t_rpdo = self.command_timeout, self.t_rpdo
            if timeout <= 0.0 or t_rpdo is None or self.nmt != pr.NMT_OPERATIONAL:
                return
            rpdo_age = now - t_rpdo
            sync_age = now - (t_rpdo if self.t_sync is None else self.t_sync)
            if rpdo_age >= timeout or (sync_age >= timeout and rpdo_age > 0.5 * timeout):
                self.abort_connection(pr.EMCY_RPDO_TIMEOUT, now, f"no RPDO for {rpdo_age * 1e3:.1f} ms "
                                      f"(event timer {timeout * 1e3:.0f} ms)")
            elif sync_age >= timeout:
                self.abort_connection(pr.EMCY_COMMUNICATION, now, f"no SYNC for {sync_age * 1e3:.1f} ms "
                                      f"(event timer {timeout * 1e3:.0f} ms)")
        elif self.transient() and now - self.t_state >= self.internal_cycle:
            self.automatic(now)

    def transient(self) -> bool:
        """In a state that ends by itself at the next internal cycle (14; 12 with 0x605A in 1..4)."""
        return self.state == S402.FAULT_REACTION_ACTIVE or (self.state == S402.QUICK_STOP_ACTIVE
                                                            and self.qs_option in QS_OPTIONS_TO_DISABLED)

    def next_deadline(self) -> float | None:
        """Own-clock time of this drive's next :meth:`supervise` event (None: nothing pending)."""
        state = self.state
        if state == S402.OPERATION_ENABLED:
            if self.command_timeout <= 0.0 or self.t_rpdo is None or self.nmt != pr.NMT_OPERATIONAL:
                return None
            return min(self.t_rpdo, self.t_rpdo if self.t_sync is None else self.t_sync) + self.command_timeout
        if self.transient():
            return self.t_state + self.internal_cycle
        return None

    def rearmed(self) -> None:
        """The first RPDO1 after a reaction that left the drive enabled (0x6007 = 0): the
        communication error is gone (EMCY error reset)."""
        if self.error_code in _SUPERVISION_CODES and self.state == S402.OPERATION_ENABLED:
            self.error_code = self.error_register = pr.EMCY_NO_ERROR
            self.emcy(pr.EMCY_NO_ERROR, 0)

    def check_liveness(self, now: float) -> None:
        """SYNC, after the transitions: count the SYNCs in OE that did not change the master cycle counter."""
        if self.state != S402.OPERATION_ENABLED or not self.liveness_limit or not self.counter_mapped:
            self.stale_syncs = 0
        elif self.counter_fresh:
            self.stale_syncs = 0
        else:
            self.stale_syncs += 1
            if self.stale_syncs >= self.liveness_limit:
                self.abort_connection(pr.EMCY_LIVENESS, now, f"master cycle counter 0x2000 unchanged for "
                                      f"{self.stale_syncs} SYNCs (limit 0x2001 = {self.liveness_limit})")

    def torque_command(self) -> float:
        """N m this drive applies over the coming period (none unless NMT operational, OPERATION
        ENABLED and in mode 10)."""
        if (self.state != S402.OPERATION_ENABLED or self.mode_display != ob.MODE_CST
                or self.nmt != pr.NMT_OPERATIONAL):
            return 0.0
        t = max(-self.max_torque, min(self.max_torque, self.target))
        return t * self.rated * 1e-3

    def tpdo_values(self, index: int) -> int:
        """Current raw value of the TPDO-mappable object ``index``."""
        if index == ob.STATUSWORD:
            return self.statusword
        if index == ob.POSITION_ACTUAL:
            return self.position
        if index == ob.TORQUE_ACTUAL:
            return self.torque_raw
        if index == ob.VELOCITY_ACTUAL:
            return self.velocity
        return self.mode_display


class Emulated402Drives:
    """``len(node_ids)`` emulated CiA 402 drives on one python-can channel, sharing ``plant``.

    Node ``node_ids[i]`` drives plant drive ``i``. ``plant`` needs ``step(u)``,
    ``encoder_angles()``, ``drive_velocities()``, ``applied_torque`` and ``restart_disturbance()``
    (called once, when every node is first OPERATION ENABLED): the :class:`sim_hw.plant.Plant`
    interface. Serve the bus with :meth:`start` (own thread) or :meth:`poll` (caller's thread);
    not both at once.
    ``clock`` drives the heartbeat producers and the self-protection timers (tests pass a
    simulated clock). ``sync_time`` (s) is the CPU time of the last SYNC handling (plant step
    included). ``reactions`` holds the latest self-protection reactions as
    ``(t, node id, EMCY code, text)`` (appended by the serving thread; a bounded deque),
    ``reaction_count`` counts them all. ``vendor_id`` / ``product_code``: the identity 0x1018 of every
    node (serial number = node id).
    """

    def __init__(self, plant: Any, *, channel: str, interface: str = "virtual", bitrate: int | None = None,
                 node_ids: Iterable[int] = (1, 2, 3, 4), rated_torque: float = 0.25,
                 counts_per_rev: int = 1_048_576, heartbeat: float = 0.1, max_torque: float = 1.0,
                 faults: FaultInjector | None = None, clock: Callable[[], float] = time.monotonic,
                 bus: can.BusABC | None = None, vendor_id: int = ob.VENDOR_ID,
                 product_code: int = ob.PRODUCT_CODE) -> None:
        self.plant = plant
        #: deadlines from the frames' receive timestamps (module docstring): the real clock and a bus
        #: opened here on an interface of WALL_CLOCK_STAMPS
        self.rx_timestamps = clock is time.monotonic and bus is None and interface in WALL_CLOCK_STAMPS
        self.faults = faults
        self._clock = clock
        if bus is None:
            options = bus_options(interface)
            bus = (can.Bus(interface=interface, channel=channel, **options) if bitrate is None
                   else can.Bus(interface=interface, channel=channel, bitrate=bitrate, **options))
        self.bus = bus
        od_kwargs = dict(rated_torque=rated_torque, counts_per_rev=counts_per_rev, heartbeat=heartbeat,
                         max_torque_permille=min(65535, round(max_torque / rated_torque * 1000)),
                         vendor_id=vendor_id, product_code=product_code)
        self._rx: dict[int, tuple[EmulatedDrive, _Pdo]] = {}
        self._sync_cob = pr.COB_SYNC
        self.nodes: list[EmulatedDrive] = []
        self.nodes = [EmulatedDrive(self, nid, i, od_kwargs) for i, nid in enumerate(node_ids)]
        self._enabled_once = False               # all nodes OPERATION ENABLED once: Plant.restart_disturbance
        self._by_id = {d.node_id: d for d in self.nodes}
        self._index_cob_ids()
        self._u = np.zeros(len(self.nodes))
        self.sync_count = 0
        self.sync_time = 0.0
        self.reactions: deque[tuple[float, int, int, str]] = deque(maxlen=256)
        self.reaction_count = 0             # reactions ever appended (the deque keeps the latest)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        now = clock()
        for d in self.nodes:
            d.next_hb = now
            self._send(d.node_id, d.hb_msg.arbitration_id, bytes([pr.NMT_BOOT_UP]))

    # ------------------------------------------------------------------ serving
    def start(self, priority: int = 0) -> None:
        """Serve the bus from a background thread until :meth:`stop` (:meth:`serve` in that thread).

        ``priority`` 1..99 runs that thread SCHED_FIFO (:func:`set_realtime`); :class:`DriveError`
        when not permitted. 0 = the caller's policy."""
        if self._thread is not None:
            return
        check_priority(priority)
        self._stop.clear()
        ready = threading.Event()
        failed: list[DriveError] = []
        self._thread = threading.Thread(target=self._serve_thread, args=(priority, ready, failed),
                                        name="emulated402", daemon=True)
        self._thread.start()
        ready.wait()
        if failed:
            self.stop()
            raise failed[0]

    @property
    def serving(self) -> bool:
        """True while the background thread of :meth:`start` serves the bus."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        """Stop the background thread (frames then wait for :meth:`poll`)."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None

    def poll(self) -> int:
        """Handle every frame already received, then the own-clock timers (self-protection, transient
        states) and due heartbeats; returns the number of frames."""
        n = 0
        recv = self.bus.recv
        while True:
            msg = recv(0.0)
            if msg is None:
                break
            self.handle(msg)
            n += 1
        self.supervise(self._clock())
        return n

    def supervise(self, now: float) -> None:
        """The own-clock checks of every drive at ``now``, then due heartbeats."""
        for d in self.nodes:
            d.supervise(now)
        self._heartbeats(now)

    def next_due(self, now: float) -> float:
        """Own-clock time of the next timer event (heartbeat, deadline, transient state), at most one
        tick after ``now``."""
        due = now + _TICK
        for d in self.nodes:
            if d.hb_period > 0.0 and d.next_hb < due:
                due = d.next_hb
            t = d.next_deadline()
            if t is not None and t < due:
                due = t
        return due

    def _serve_thread(self, priority: int, ready: threading.Event, failed: list[DriveError]) -> None:
        try:
            set_realtime(priority)
        except DriveError as exc:
            failed.append(exc)
            ready.set()
            return
        ready.set()
        self.serve(self._stop)

    def serve(self, stop: threading.Event, idle: Callable[[], None] | None = None) -> None:
        """Serve the bus in the calling thread until ``stop`` is set: each frame as it comes, the timers
        at their deadlines (waking by itself at the next one). :meth:`start` runs it in a thread of its
        own; ``rtctrl emulate`` in its main thread, then the only thread of the process (no other
        thread contends for the GIL when a deadline is due). ``idle`` is called whenever the next timer
        is at least 1 ms away: the place for the caller's I/O (printing), clear of the deadlines."""
        recv, clock = self.bus.recv, self._clock
        while not stop.is_set():
            now = clock()
            due = self.next_due(now)
            if idle is not None and due - now >= _IDLE_GAP:
                idle()
                now = clock()
            msg = recv(min(_TICK, max(0.0, due - now)))     # wake at the next deadline
            if msg is not None:
                self.handle(msg)
            self.supervise(clock())

    def close(self) -> None:
        """Stop serving and release the bus (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        self.bus.shutdown()

    def __enter__(self) -> "Emulated402Drives":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def node(self, node_id: int) -> EmulatedDrive:
        """The emulated device with CANopen node id ``node_id``."""
        return self._by_id[node_id]

    # ------------------------------------------------------------------ frames
    def handle(self, msg: can.Message) -> None:
        """Dispatch one received frame."""
        cid = msg.arbitration_id
        hit = self._rx.get(cid)
        if hit is not None:
            node, pdo = hit
            if node.nmt != pr.NMT_OPERATIONAL:
                return
            if len(msg.data) < pdo.codec.size:      # CiA 301: not processed, EMCY length error
                node.emcy(pr.EMCY_PDO_LENGTH, _ERR_REG_PDO_LENGTH)
                return
            pdo.latched = bytes(msg.data)
            if pdo is node.rpdo[0]:                 # arms / feeds the RPDO1 deadline monitoring
                now = self._arrival(msg)
                if node.t_rpdo is None:
                    node.t_sync = now               # from here a SYNC must apply the RPDOs
                    node.rearmed()
                node.t_rpdo = now
        elif cid == self._sync_cob:
            self.on_sync(self._arrival(msg))
        elif cid == pr.COB_NMT:
            self._nmt(msg.data[0], msg.data[1] if len(msg.data) > 1 else pr.NMT_ALL_NODES)
            self._heartbeats(self._clock())
        elif pr.COB_SDO_RX < cid <= pr.COB_SDO_RX + pr.MAX_NODE_ID:
            server = self._by_id.get(cid - pr.COB_SDO_RX)
            if server is not None:
                server.local.sdo.on_request(cid, msg.data, msg.timestamp)
                if server.pdo_dirty:
                    server.reload()

    def _arrival(self, msg: can.Message) -> float:
        """Own-clock time at which ``msg`` reached the drives (see the module docstring: its receive
        timestamp when :attr:`rx_timestamps`, else now)."""
        now = self._clock()
        if self.rx_timestamps:
            age = time.time() - msg.timestamp
            if 0.0 <= age < _MAX_FRAME_AGE:
                return now - age
        return now

    def _index_cob_ids(self) -> None:
        self._rx = {p.cob_id: (d, p) for d in self.nodes for p in d.rpdo if p.enabled}
        self._sync_cob = self.nodes[0].sync_cob if self.nodes else pr.COB_SYNC

    def _nmt(self, command: int, target: int) -> None:
        for d in self.nodes:
            if target not in (pr.NMT_ALL_NODES, d.node_id):
                continue
            if d.pdo_dirty:
                d.reload()
            if command in pr.NMT_TARGET_STATE:
                d.nmt = pr.NMT_TARGET_STATE[command]
                d.disarm()                      # monitoring re-armed by the first RPDO1 in the new state
                d.next_hb = self._clock()       # report the new state with the next heartbeat check, at once
            elif command in (pr.NMT_RESET_NODE, pr.NMT_RESET_COMMUNICATION):
                d.reset_application() if command == pr.NMT_RESET_NODE else d.reset_communication()
                self._send(d.node_id, d.hb_msg.arbitration_id, bytes([pr.NMT_BOOT_UP]))
                d.next_hb = self._clock()
                self._index_cob_ids()

    def _send(self, node_id: int, can_id: int, data: bytes) -> None:
        if self.faults is not None and self.faults.is_silent(node_id):
            return
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _send_msg(self, node_id: int, msg: can.Message) -> None:
        if self.faults is not None and self.faults.is_silent(node_id):
            return
        self.bus.send(msg)

    def _heartbeats(self, now: float) -> None:
        for d in self.nodes:
            if d.hb_period > 0.0 and now >= d.next_hb:
                d.next_hb = max(d.next_hb + d.hb_period, now)
                d.hb_msg.data[0] = d.nmt
                self._send_msg(d.node_id, d.hb_msg)

    def on_sync(self, now: float | None = None) -> None:
        """One SYNC (arrived at ``now`` on the own clock; default: now): latch RPDOs, 402 transitions,
        one plant step, TPDOs (see the module timing)."""
        t0 = time.perf_counter()
        if now is None:
            now = self._clock()
        faults = self.faults if self.faults is not None and not self.faults.idle else None
        u = self._u
        for d in self.nodes:
            for msg in d.held:
                self._send_msg(d.node_id, msg)
            d.held.clear()
            if d.nmt == pr.NMT_OPERATIONAL:
                d.latch()
                if d.t_rpdo is not None:
                    d.t_sync = now
            d.advance_state(now)
            d.check_liveness(now)
            if faults is not None:
                f = faults.take_drive_fault(d.node_id)
                if f is not None:
                    d.fault(*f, now)
            u[d.index] = d.torque_command()
        if not self._enabled_once and all(d.state == S402.OPERATION_ENABLED for d in self.nodes):
            self._enabled_once = True            # the disturbance's time starts with the run
            self.plant.restart_disturbance()
        self.plant.step(u)
        angles = self.plant.encoder_angles()
        velocities = self.plant.drive_velocities()
        applied = self.plant.applied_torque
        for d in self.nodes:
            i = d.index
            angle = angles[i] + (faults.encoder_offset(d.node_id) if faults is not None else 0.0)
            d.position = round(angle * d.counts_per_rad)
            d.velocity = round(velocities[i] * d.counts_per_rad)
            d.torque_raw = round(applied[i] / d.rated * 1000.0) if u[i] != 0.0 else 0
            d.statusword = STATUSWORD[d.state]
            if d.nmt != pr.NMT_OPERATIONAL:
                continue
            action = None                   # one fault decision per node and SYNC, for all its TPDOs
            for pdo in d.tpdo:
                if not pdo.enabled:
                    continue
                pdo.countdown -= 1
                if pdo.countdown > 0:
                    continue
                pdo.countdown = max(pdo.trans_type, 1)
                if action is None:
                    action = faults.tpdo_action(d.node_id) if faults is not None else SEND
                if action == DROP:
                    continue
                values = [d.tpdo_values(index) for index in pdo.fields]
                if action == DELAY:
                    d.held.append(can.Message(arbitration_id=pdo.cob_id, data=pdo.codec.pack(*values),
                                              is_extended_id=False))
                    continue
                pdo.codec.pack_into(pdo.msg.data, 0, *values)
                self._send_msg(d.node_id, pdo.msg)
        if faults is not None:
            faults.end_sync()
        self.sync_count += 1
        self.sync_time = time.perf_counter() - t0


def check_priority(priority: int) -> None:
    """:class:`DriveError` unless ``priority`` is 0 (off) or a SCHED_FIFO priority 1..99."""
    if not 0 <= priority <= 99:
        raise DriveError(f"SCHED_FIFO priority must be 1..99 (0 = off), got {priority}")


def set_realtime(priority: int) -> None:
    """Run the calling thread SCHED_FIFO at ``priority`` 1..99 (0: leave its policy), as a drive's firmware
    is hard real-time: its timers fire on time on a loaded host too. :class:`DriveError` when not
    permitted (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO)."""
    check_priority(priority)
    if not priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))   # this thread only
    except (AttributeError, OSError) as exc:
        raise DriveError(f"cannot serve the emulated drives with SCHED_FIFO priority {priority}: {exc} "
                         "(needs root, CAP_SYS_NICE or RLIMIT_RTPRIO)") from None


def from_config(drives_cfg: DrivesConfig, plant: Any, *, max_torque: float, faults: FaultInjector | None = None,
                clock: Callable[[], float] = time.monotonic) -> Emulated402Drives:
    """Emulated drives matching a ``drives`` config section (same channel, node ids, scaling); ``max_torque``
    N m is their power-on max torque 0x6072. Booted, not yet served (:meth:`Emulated402Drives.start`)."""
    return Emulated402Drives(plant, channel=drives_cfg.channel, interface=drives_cfg.interface,
                             node_ids=drives_cfg.node_ids, rated_torque=drives_cfg.rated_torque,
                             counts_per_rev=drives_cfg.counts_per_rev, heartbeat=drives_cfg.heartbeat_producer,
                             max_torque=max_torque, faults=faults, clock=clock)
