"""CiA 402 master over python-can: composes setup, the cyclic codec and fault detection.

* :mod:`drivers.canopen402.setup` - NMT boot and SDO configuration (``configure()``, not RT), on the
  object dictionary of the EDS / DCF ``drives.eds`` (:mod:`drivers.canopen402.eds`; each node's
  identity 0x1018 checked against it);
* :mod:`drivers.canopen402.codec` - the cyclic frames (RPDO1 + SYNC out; TPDO1, EMCY,
  heartbeat in; velocity from the encoder counts);
* :mod:`drivers.canopen402.faults` - fault detection, a pure function of a cycle's samples;
* this module - the lifecycle (402 enable / disable / fault-reset sequences) and the bus I/O.

One cycle (RT-safe)::

    read():  [no SYNC pending -> send RPDOs (current command) + SYNC]
             drain the receive queue (waiting at most drives.read_timeout for
             missing TPDOs) into the decoder; staleness and velocity per drive;
             detect() -> Feedback.fault, events, FAULT
    write(u): RPDO1 (controlword 0x000F, target torque, master cycle counter) per drive, then SYNC

configure() ends with one SYNC whose TPDOs it awaits (up to drives.boot_timeout), so the
first read() knows every drive's state even when the drives answer slowly. It also sets the
drives' self-protection up (:mod:`drivers.canopen402.setup`): from the first RPDO in OPERATION
ENABLED, a drive that gets no RPDO or SYNC for drives.command_timeout, or drives.liveness_cycles
SYNCs with an unchanged master cycle counter, quick-stops by itself (EMCY 0x8250 / 0x8100 /
0xFF01, reported here as a fault). So after activate() the master must keep cycling: every
read() without a write() sends its own RPDOs and SYNC.

RT-safe here means no I/O beyond the bus frames, no locks, no logging; python-can
allocates one Message per received frame, and a fault's event text is formatted
once, when it happens.

Detection (see :mod:`drivers.canopen402.faults`): each finding that faults a drive
marks ``Feedback.fault[i]``, appends an event and moves the set to FAULT within
the read that sees it; the torque command drops to zero at once (the next RPDO
carries 0 N m).

``quick_stop()`` sends RPDO1 = (quick stop 0x0002, 0) to every drive at
once; the drives latch it at the next SYNC, which this master sends in the
same call when no SYNC is pending, else right after the next read's drain -
either way within one cycle.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Callable, Iterable

import can
import numpy as np

from drivers.base import DriveSet, DriveWiring, Feedback
from drivers.canopen402 import protocol as pr
from drivers.canopen402.bus import check_budget, cycle_budget
from drivers.canopen402.codec import CommandFrames, FeedbackDecoder, nmt_frame
from drivers.canopen402.faults import FaultLimits, detect
from drivers.canopen402.setup import configure_drives, open_bus
from drivers.canopen402.state402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET,
                                         CW_QUICK_STOP, CW_SHUTDOWN, S402, command_towards, is_fault,
                                         state_of)
from rtctrl.errors import ConfigError, DriveFaultError, DriveStateError, DriveTimeoutError

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig

_INT16_MAX = 32767
_UINT16_MAX = 65535


class CiA402DriveSet(DriveSet):
    """``len(drives_cfg.node_ids)`` CiA 402 torque drives on one CAN bus.

    ``period`` s is the control period (= SYNC period), ``torque_limit`` N m
    the command clip (robot.u_max). ``peer`` (optional) is an in-process bus
    peer with ``poll()`` / ``stop()`` - the inline emulated drives: the
    master stops its thread after configuration and polls it right after
    each SYNC. ``owned`` objects are ``close()``d at shutdown. ``bus`` reuses
    an open python-can bus instead of opening ``drives_cfg.interface/channel``.
    RT-safe: ``read``, ``write``, ``quick_stop`` (see :class:`drivers.base.DriveSet`).
    """

    def __init__(self, drives_cfg: DrivesConfig, *, period: float, torque_limit: float, peer: Any = None,
                 owned: Iterable[Any] = (), clock: Callable[[], float] = time.monotonic,
                 bus: can.BusABC | None = None) -> None:
        self.cfg = drives_cfg
        node_ids = tuple(drives_cfg.node_ids)
        super().__init__(len(node_ids), torque_limit, clock=clock)
        self.node_ids = node_ids
        self.period = float(period)
        self._out = CommandFrames(node_ids, rated_torque=drives_cfg.rated_torque, sync_cob_id=drives_cfg.sync_cob_id)
        self._in = FeedbackDecoder(node_ids, self.feedback, counts_per_rev=drives_cfg.counts_per_rev,
                                   rated_torque=drives_cfg.rated_torque, period=self.period, clock=clock,
                                   error_classes=drives_cfg.interface == "socketcan")
        self.budget = cycle_budget(self.period, drives_cfg.bitrate, self.n, self._out.codec.size,
                                   self._in.codec.size, drives_cfg.heartbeat_producer)
        check_budget(self.budget, drives_cfg.bus_load_max)
        if torque_limit * self._out.permille_per_nm > _INT16_MAX:
            raise ConfigError("drives.rated_torque", f"{drives_cfg.rated_torque:g} N m is too small: the int16 "
                              f"target torque 0x6071 cannot reach robot.u_max = {torque_limit:g} N m")
        self._limits = FaultLimits.of(drives_cfg, self.period)
        self._peer = peer
        self._owned = tuple(owned)
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._pending = False           # a SYNC was sent whose TPDOs read() has not drained yet
        self._sync_after_read = False   # quick_stop() after write(): send the next SYNC right after the drain
        self._last_fault = ""
        self._enabled = False           # drives are expected in OPERATION ENABLED (after activate())
        self.frames_sent = 0
        self.frames_received = 0

    @classmethod
    def open(cls, settings: DrivesConfig, wiring: DriveWiring) -> CiA402DriveSet:
        """The master of ``settings`` (UNCONFIGURED) with ``wiring``'s period, torque limit, bus, peer and
        owned objects; ``wiring.plant_factory`` is not used (emulated drives are wired as peer / owned)."""
        return cls(settings, period=wiring.period, torque_limit=wiring.torque_limit, peer=wiring.peer,
                   owned=wiring.owned, bus=wiring.bus)

    @property
    def owned(self) -> tuple[Any, ...]:
        """The objects closed at shutdown (e.g. the emulated drives of ``drives.emulate``)."""
        return self._owned

    # ------------------------------------------------------------------ configuration (not RT)
    def _configure(self) -> None:
        try:
            self._bus = self._given_bus if self._given_bus is not None else open_bus(self.cfg)
            permille = min(_UINT16_MAX, round(self.torque_limit * self._out.permille_per_nm))
            configure_drives(self._bus, self.cfg, period=self.period, max_torque_permille=permille)
        except BaseException:
            self._shutdown()
            raise
        if self._peer is not None:
            self._peer.stop()
        self._drain_all()
        self._in.heartbeats_seen(self._clock())
        self._out.set_controlword(CW_SHUTDOWN)
        try:
            self._prime()
        except BaseException:
            self._shutdown()
            raise

    def _prime(self) -> None:
        """The end of configure(): one SYNC whose TPDOs are awaited (up to ``drives.boot_timeout``), so
        that every drive's feedback is known before the first read() - also from drives that answer a
        SYNC slower than ``drives.read_timeout`` (emulated drives in another process, a loaded host)."""
        bus = self._open_bus()
        self._out.zero_torque()
        self._send_cycle(bus)
        self._pending = False
        dec = self._in
        dec.begin()
        deadline = time.monotonic() + self.cfg.boot_timeout
        while not dec.all_fresh():
            left = deadline - time.monotonic()
            msg = bus.recv(left) if left > 0.0 else None
            if msg is None:
                missing = [nid for nid, ok in zip(self.node_ids, dec.samples.fresh) if not ok]
                raise DriveTimeoutError(f"nodes {missing} sent no TPDO after a SYNC within drives.boot_timeout="
                                        f"{self.cfg.boot_timeout:g} s (drives.channel={self.cfg.channel})")
            self.frames_received += 1
            dec.decode(msg)
        dec.end()
        dec.reset(self._clock())

    # ------------------------------------------------------------------ 402 sequences (not RT)
    def _sequence(self, target: S402, what: str) -> None:
        """Exchange cycles, stepping every drive's state machine towards ``target``."""
        deadline = time.monotonic() + self.cfg.enable_timeout
        fb, cw = self.feedback, self._out.controlword
        while True:
            if fb.fault.any():
                raise DriveFaultError(f"{what}: fault detected: {self._last_fault}")
            states = [state_of(int(s)) for s in fb.status]
            if all(s == target for s in states):
                return
            for i, s in enumerate(states):
                if s == S402.FAULT and target != S402.FAULT:
                    raise DriveFaultError(f"{what}: node {self.node_ids[i]} is in FAULT (call fault_reset())")
                command = command_towards(s, target)
                if command is not None:
                    cw[i] = command
            if time.monotonic() > deadline:
                raise DriveTimeoutError(f"{what}: drives did not reach {target.name} within drives.enable_timeout="
                                        f"{self.cfg.enable_timeout:g} s (states {[s.name for s in states]})")
            self._exchange()

    def _exchange(self) -> None:
        """One SYNC cycle outside the loop (paced by the period unless the peer is inline)."""
        self._out.zero_torque()
        self._collect()
        if self._peer is None:
            time.sleep(self.period)

    def _activate(self) -> None:
        self._exchange()
        self._sequence(S402.OPERATION_ENABLED, "activate")
        self._out.set_controlword(CW_ENABLE_OPERATION)
        self._enabled = True

    def _deactivate(self) -> None:
        self._enabled = False
        self._sequence(S402.READY_TO_SWITCH_ON, "deactivate")

    def _fault_reset(self) -> None:
        fb, cw = self.feedback, self._out.controlword
        self._out.set_controlword(CW_DISABLE_VOLTAGE)     # bit 7 low first: the reset is the rising edge
        self._exchange()
        for i, s in enumerate(fb.status):
            cw[i] = CW_FAULT_RESET if is_fault(int(s)) else CW_DISABLE_VOLTAGE
        self._clear_detection()
        self._exchange()
        deadline = time.monotonic() + self.cfg.enable_timeout
        while any(is_fault(int(s)) for s in fb.status) or fb.stale.any():
            if time.monotonic() > deadline:
                raise DriveFaultError(f"fault_reset: drives still faulted or silent after drives.enable_timeout="
                                      f"{self.cfg.enable_timeout:g} s (status "
                                      f"{[hex(int(s)) for s in fb.status]}, stale {fb.stale.tolist()})")
            self._exchange()
        self._out.set_controlword(CW_DISABLE_VOLTAGE)
        self._clear_detection()

    def _clear_detection(self) -> None:
        self.feedback.fault[:] = False
        self._in.reset(self._clock())

    def _shutdown(self) -> None:
        bus = self._bus
        try:
            if bus is not None:
                self._out.set_controlword(CW_DISABLE_VOLTAGE)
                self._out.zero_torque()
                self._send_rpdos(bus)
                bus.send(self._out.sync)
                bus.send(nmt_frame(pr.NMT_ENTER_PRE_OPERATIONAL))
        except can.CanError:
            pass
        finally:
            if bus is not None and self._given_bus is None:
                bus.shutdown()
            self._bus = None
            for obj in self._owned:
                obj.close()

    # ------------------------------------------------------------------ cyclic path (RT-safe)
    def _open_bus(self) -> can.BusABC:
        bus = self._bus
        if bus is None:
            raise DriveStateError("drive bus is closed")
        return bus

    def _send_rpdos(self, bus: can.BusABC) -> None:
        """RPDO1 (controlword, target torque) to every drive."""
        send = bus.send
        for msg in self._out.pack():
            send(msg)
        self.frames_sent += self.n

    def _send_cycle(self, bus: can.BusABC) -> None:
        """RPDO1 to every drive, then SYNC; an inline peer handles them at once."""
        self._send_rpdos(bus)
        bus.send(self._out.sync)
        self.frames_sent += 1
        self._pending = True
        if self._peer is not None:
            self._peer.poll()

    def _write(self, torque: np.ndarray) -> None:
        self._out.set_torque(torque)
        self._send_cycle(self._open_bus())      # controlword stays ENABLE OPERATION (set by activate)

    def _quick_stop(self) -> None:
        """Quick-stop RPDOs to every drive, then (unless a SYNC is pending) the SYNC that latches them.
        Every frame is tried even when one fails to send (a full transmit buffer refuses one frame,
        not the others); the first error is raised after the last frame."""
        self._enabled = False
        self._out.set_controlword(CW_QUICK_STOP)
        self._out.zero_torque()
        bus = self._bus
        if bus is None:
            return
        error: Exception | None = None
        for msg in self._out.pack():
            try:
                bus.send(msg)
                self.frames_sent += 1
            except Exception as exc:  # noqa: BLE001 - the other drives must still get their stop
                error = error or exc
        if self._pending:
            self._sync_after_read = True           # the pending SYNC's feedback first, then this SYNC
        else:
            try:
                bus.send(self._out.sync)
                self.frames_sent += 1
                self._pending = True               # (only a SYNC sent has feedback to wait for)
                if self._peer is not None:
                    self._peer.poll()
            except Exception as exc:  # noqa: BLE001
                error = error or exc
        if error is not None:
            raise error

    def _on_fault(self) -> None:
        self._out.zero_torque()
        self._enabled = False

    def _read(self) -> Feedback:
        self._collect()
        return self.feedback

    def _drain_all(self) -> None:
        recv = self._open_bus().recv
        while recv(0.0) is not None:
            pass

    def _collect(self) -> None:
        """Drain this cycle's frames into ``feedback`` and apply what fault detection finds."""
        bus = self._open_bus()
        if not self._pending:
            self._send_cycle(bus)
        self._pending = False
        dec = self._in
        dec.begin()
        recv, decode, all_fresh = bus.recv, dec.decode, dec.all_fresh
        wait_until = None if self._peer is not None else time.monotonic() + self.cfg.read_timeout
        received = 0
        while True:
            msg = recv(0.0)
            if msg is None:
                if wait_until is None or all_fresh():
                    break
                left = wait_until - time.monotonic()
                if left <= 0.0:
                    break
                msg = recv(left)
                if msg is None:
                    break
            received += 1
            decode(msg)
        self.frames_received += received
        dec.end()
        fb = self.feedback
        fb.t = now = self._clock()
        for found in detect(dec.samples, fb.fault, now, self._enabled, self._limits):
            if found.fault:
                if found.drive < 0:                     # the bus: every drive
                    fb.fault[:] = True
                else:
                    fb.fault[found.drive] = True
                self._out.zero_torque()
                self._last_fault = found.text
            self._event(found.code, found.text)
        if self._sync_after_read:
            self._sync_after_read = False
            self._send_cycle(bus)
