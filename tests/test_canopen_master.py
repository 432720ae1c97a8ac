"""Our CiA 402 master against the emulated drives on a real python-can virtual bus.

The emulated drives are stepped inline (right after each SYNC) and use a
simulated clock, so every cycle is deterministic. A separate listener bus on
the same channel records every frame; the tests decode them with ``struct``
on their own, independently of the master's codec.
"""
from __future__ import annotations

import dataclasses
import math
import os
import struct
import time
import uuid

import can
import numpy as np
import pytest

from drive_reaction import EMCY, silent_master_reactions
from drivers.base import DriveState
from drivers.canopen402 import CiA402DriveSet
from drivers.canopen402 import objects as ob
from drivers.canopen402.bus import frame_bits
from drivers.canopen402.state402 import S402, STATUSWORD
from rtctrl import config
from rtctrl.assembly import build_plant
from rtctrl.errors import BusConfigError, ConfigError, DriveFaultError, DriveStateError, DriveTimeoutError
from sim_hw.emulated402 import Emulated402Drives
from sim_hw.faults import FaultInjector

TS = 0.002
RPDO = "<HhB"           # RPDO1: controlword, target torque, master cycle counter (drivers.canopen402.objects)


class Clock:
    """Simulated time shared by master and drives (advanced by the test, one period per cycle)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Rig:
    def __init__(self, bus=None, **drives):
        cfg = config.default()
        self.channel = f"m-{uuid.uuid4().hex}"
        self.dcfg = dataclasses.replace(cfg.drives, backend="canopen402", channel=self.channel, **drives)
        self.cfg = dataclasses.replace(cfg, drives=self.dcfg,
                                       disturbance=dataclasses.replace(cfg.disturbance, enabled=False))
        self.clock = Clock()
        self.faults = FaultInjector(seed=1)
        self.listener = can.Bus(interface="virtual", channel=self.channel)
        self.plant = build_plant(self.cfg)
        self.emu = Emulated402Drives(self.plant, channel=self.channel, node_ids=self.dcfg.node_ids,
                                     rated_torque=self.dcfg.rated_torque, counts_per_rev=self.dcfg.counts_per_rev,
                                     heartbeat=self.dcfg.heartbeat_producer, faults=self.faults, clock=self.clock)
        self.emu.start()
        self.bus = bus(self.channel) if bus is not None else None   # a bus of the test's (not closed by the set)
        self.drives = CiA402DriveSet(self.dcfg, period=TS, torque_limit=self.cfg.robot.u_max, peer=self.emu,
                                     owned=(self.emu,), clock=self.clock, bus=self.bus)

    def up(self, activate=True):
        self.drives.configure()
        if activate:
            self.drives.activate()
        self.frames()
        return self

    def cycle(self, u=None):
        self.clock.t += TS
        fb = self.drives.read()
        if u is not None and self.drives.state == DriveState.ACTIVE:
            self.drives.write(np.asarray(u, dtype=float))
        return fb

    def frames(self):
        out = []
        while (msg := self.listener.recv(0.0)) is not None:
            out.append(msg)
        return out

    def close(self):
        self.drives.shutdown()
        self.listener.shutdown()
        if self.bus is not None:
            self.bus.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(**drives):
        r = Rig(**drives)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _event_codes(drives):
    return [code for _t, code, _text in drives.events]


# ----------------------------------------------------------------------------- configuration
def test_sdo_configuration_sets_mode_10_and_documented_mapping(rig):
    r = rig().up(activate=False)
    for nid in r.dcfg.node_ids:
        node = r.emu.node(nid)
        assert node.mode_display == ob.MODE_CST
        rp, tp = node.rpdo, node.tpdo
        assert rp[0].enabled and tp[0].enabled and not rp[1].enabled and not tp[1].enabled
        assert (rp[0].cob_id, tp[0].cob_id) == (0x200 + nid, 0x180 + nid)
        assert rp[0].trans_type == tp[0].trans_type == 1
        store = node.local.data_store          # what the SDO downloads left in the device
        assert [struct.unpack("<L", store[0x1600][s])[0] for s in (1, 2, 3)] == [0x60400010, 0x60710010,
                                                                                  0x20000008]
        assert [struct.unpack("<L", store[0x1A00][s])[0] for s in (1, 2, 3)] == [0x60410010, 0x60640020,
                                                                                  0x60770010]
        assert struct.unpack("<H", store[0x1017][0])[0] == 100                 # heartbeat ms
        assert struct.unpack("<L", store[0x1006][0])[0] == 2000                # cycle period us
        assert struct.unpack("<H", store[0x6072][0])[0] == 4000                # u_max / rated permille
        # self-protection: RPDO1 deadline (ms), abort connection = quick stop, liveness limit (SYNCs)
        assert struct.unpack("<H", store[0x1400][5])[0] == round(r.dcfg.command_timeout * 1000)
        assert struct.unpack("<h", store[0x6007][0])[0] == 3
        assert struct.unpack("<B", store[0x2001][0])[0] == r.dcfg.liveness_cycles
        assert (node.command_timeout, node.abort_option, node.liveness_limit) == (r.dcfg.command_timeout, 3,
                                                                                  r.dcfg.liveness_cycles)
        assert node.counter_mapped
        assert node.nmt == 5


def test_frames_on_the_bus_match_documented_mapping_byte_for_byte(rig):
    r = rig().up()
    rated, cpr = r.dcfg.rated_torque, r.dcfg.counts_per_rev
    u = np.array([0.1, -0.05, 0.0123, -0.2])
    r.cycle([0.0] * 4)
    before = r.frames()
    r.cycle(u)
    frames = r.frames()
    ids = [m.arbitration_id for m in frames]
    # write(): RPDO1 of each node, then SYNC; then the inline drives answer with TPDO1 each.
    assert ids[:5] == [0x201, 0x202, 0x203, 0x204, 0x080]
    assert sorted(ids[5:]) == [0x181, 0x182, 0x183, 0x184]
    assert frames[4].dlc == 0
    previous = struct.unpack(RPDO, bytes([m for m in before if m.arbitration_id == 0x201][-1].data))[2]
    for i, m in enumerate(frames[:4]):
        assert m.dlc == struct.calcsize(RPDO) == 5
        cw, tq, counter = struct.unpack(RPDO, bytes(m.data))
        assert cw == 0x000F and tq == round(u[i] / rated * 1000)
        assert counter == (previous + 1) % 256            # one master cycle later: the counter moved on
    # The next read returns exactly what the TPDOs carried; the TPDOs carry the plant's state.
    angles = r.plant.encoder_angles()
    applied = r.plant.applied_torque.copy()
    fb = r.cycle()
    for m in frames[5:]:
        i = m.arbitration_id - 0x181
        assert m.dlc == 8
        sw, pos, tq = struct.unpack("<Hih", bytes(m.data))
        assert sw == STATUSWORD[S402.OPERATION_ENABLED] == 0x1237
        assert pos == round(angles[i] * cpr / (2 * math.pi))
        assert tq == round(applied[i] / rated * 1000) == round(u[i] / rated * 1000)
        assert fb.status[i] == sw
        assert fb.angle[i] == pos * 2 * math.pi / cpr
        assert fb.torque[i] == tq * rated / 1000
    assert not fb.stale.any() and not fb.fault.any()


def test_velocity_from_counts_matches_the_plant_within_quantisation(rig):
    """fb.velocity (master: backward difference of the int32 counts) against the plant's true drive
    velocity at the same instant. Each count is rounded by <= q/2, so the second-order difference
    (3, -4, 1)/2T errs by <= 4q/2T = 2q/T from rounding, plus O(T^2) truncation (negligible here);
    after a missed TPDO the first-order difference over the gap errs by <= q/(gap T)."""
    r = rig().up()
    q = 2 * math.pi / r.dcfg.counts_per_rev
    # strong enough that a first-order difference (lag T/2: error ~ 8.5 mrad/s here) breaks the bound
    u = np.array([1.0, -0.8, 1.0, -0.6])
    r.cycle([0.0] * 4)
    worst = 0.0
    for k in range(100):
        fb = r.cycle()                                # read only: the plant is at the TPDOs' instant
        true = r.plant.drive_velocities()
        r.drives.write(u)                             # SYNC: the inline drives step the plant
        if k >= 3:                                    # two fresh samples of motion behind this one
            worst = max(worst, float(np.abs(fb.velocity - true).max()))
    assert np.abs(true).max() > 20 * 2 * q / TS       # really moving: the bound is not vacuous
    assert worst <= 2 * q / TS * 1.001
    r.faults.drop_tpdo(1, 1)
    r.cycle()
    r.drives.write(u)                                 # the SYNC whose TPDO of node 1 is dropped
    fb = r.cycle()
    assert fb.stale[0] == 1
    mid = r.plant.drive_velocities()[0]               # true rate in the middle of the 2-period gap
    r.drives.write(u)
    fb = r.cycle()                                    # fresh again: first-order difference over the gap
    assert fb.stale[0] == 0
    # the mean rate over the gap is the midpoint rate up to O(T^2); rounding of both ends <= q/(2T)
    assert abs(fb.velocity[0] - mid) <= q / (2 * TS) * 1.001


def test_torque_is_applied_over_the_period_it_was_written_in(rig):
    """Written in cycle k -> the plant steps once with it at SYNC k; read k+1 sees the result."""
    r = rig().up()
    r.cycle([0.0] * 4)
    k0 = r.plant.k
    r.cycle([0.3, 0.0, 0.0, 0.0])
    assert r.plant.k == k0 + 1 and r.plant.applied_torque[0] == pytest.approx(0.3, abs=rated_step(r))
    r.cycle([0.0, 0.0, 0.0, 0.0])
    assert r.plant.k == k0 + 2 and r.plant.applied_torque[0] == 0.0


def rated_step(r):
    return r.dcfg.rated_torque / 1000 / 2


def test_write_clips_to_robot_limit(rig):
    r = rig().up()
    r.cycle([0.0] * 4)
    r.frames()
    r.cycle([5.0, -5.0, 0.0, 0.0])
    frames = r.frames()
    tq = [struct.unpack(RPDO, bytes(m.data))[1] for m in frames[:2]]
    assert tq == [4000, -4000] and r.plant.applied_torque[0] == 1.0


# ----------------------------------------------------------------------------- lifecycle
def test_lifecycle_rules(rig):
    r = rig()
    d = r.drives
    assert d.state == DriveState.UNCONFIGURED
    for call in (d.read, lambda: d.write(np.zeros(4)), d.activate, d.deactivate, d.fault_reset):
        with pytest.raises(DriveStateError):
            call()
    d.configure()
    with pytest.raises(DriveStateError):
        d.configure()
    with pytest.raises(DriveStateError):
        d.write(np.zeros(4))
    k0 = r.plant.k
    r.cycle()
    r.cycle()                               # INACTIVE: feedback only; each read brings its own SYNC
    assert r.plant.k == k0 + 2 and not r.plant.applied_torque.any()
    d.activate()
    assert all(r.emu.node(n).state == S402.OPERATION_ENABLED for n in r.dcfg.node_ids)
    r.cycle([0.1] * 4)
    d.deactivate()
    assert d.state == DriveState.INACTIVE
    assert all(r.emu.node(n).state == S402.READY_TO_SWITCH_ON for n in r.dcfg.node_ids)
    with pytest.raises(DriveStateError):
        d.write(np.zeros(4))
    d.shutdown()
    d.shutdown()                            # idempotent
    assert d.state == DriveState.SHUTDOWN
    for call in (d.read, lambda: d.write(np.zeros(4)), d.configure, d.activate):
        with pytest.raises(DriveStateError):
            call()
    d.quick_stop()                          # no-op after shutdown
    assert [t for _, c, t in d.events if c == "state"][-1].endswith("SHUTDOWN")


def test_quick_stop_frames_within_one_cycle(rig):
    r = rig().up()
    r.cycle([0.2] * 4)
    r.frames()
    r.drives.quick_stop()                   # after write: SYNC pending -> RPDOs now, SYNC after next drain
    assert r.drives.state == DriveState.INACTIVE
    now = r.frames()
    assert [m.arbitration_id for m in now] == [0x201, 0x202, 0x203, 0x204]
    assert all(struct.unpack(RPDO, bytes(m.data))[:2] == (0x0002, 0) for m in now)
    r.cycle()                               # next cycle: drain, then the SYNC that latches the quick stop
    assert all(r.emu.node(n).state == S402.QUICK_STOP_ACTIVE for n in r.dcfg.node_ids)
    assert not r.plant.applied_torque.any()
    r.cycle()                               # drains that SYNC's TPDOs
    r.cycle()                               # own SYNC: quick stop option code 2 -> SWITCH ON DISABLED
    assert all(r.emu.node(n).state == S402.SWITCH_ON_DISABLED for n in r.dcfg.node_ids)


def test_quick_stop_between_read_and_write_sends_sync_at_once(rig):
    r = rig().up()
    r.cycle([0.2] * 4)
    r.clock.t += TS
    r.drives.read()
    r.frames()
    k0 = r.plant.k
    r.drives.quick_stop()
    frames = r.frames()
    assert [m.arbitration_id for m in frames[:5]] == [0x201, 0x202, 0x203, 0x204, 0x080]
    assert all(struct.unpack(RPDO, bytes(m.data))[:2] == (0x0002, 0) for m in frames[:4])
    assert r.plant.k == k0 + 1 and not r.plant.applied_torque.any()


def test_reactivation_from_quick_stop_and_activate_refuses_faulted_drive(rig):
    r = rig().up()
    r.drives.quick_stop()
    r.cycle()
    r.drives.activate()
    assert r.drives.state == DriveState.ACTIVE
    r.faults.drive_fault(3)
    r.cycle([0.0] * 4)
    r.cycle()
    assert r.drives.state == DriveState.FAULT
    r.drives.quick_stop()
    assert r.drives.state == DriveState.FAULT
    with pytest.raises(DriveStateError):
        r.drives.activate()


# ----------------------------------------------------------------------------- fault detection
def test_drive_fault_emcy_detected_next_cycle(rig):
    r = rig().up()
    r.cycle([0.05] * 4)
    r.faults.drive_fault(2, code=0x2310)
    r.cycle([0.05] * 4)                      # write -> SYNC: the drive faults, sends EMCY
    emcy = [m for m in r.frames() if m.arbitration_id == 0x082]
    assert len(emcy) == 1 and struct.unpack("<HB5x", bytes(emcy[0].data)) == (0x2310, 0x03)
    assert not r.plant.applied_torque[1]      # fault reaction: torque off at once
    fb = r.cycle()                           # first read after the fault
    assert r.drives.state == DriveState.FAULT
    assert fb.fault.tolist() == [False, True, False, False]
    codes = _event_codes(r.drives)
    assert codes.count("emcy") == 1
    with pytest.raises(DriveStateError):
        r.drives.write(np.zeros(4))
    # The master's own next SYNC carries zero torque for every drive (command dropped on detection).
    r.frames()
    r.cycle()
    rpdo = [struct.unpack(RPDO, bytes(m.data))[1] for m in r.frames() if 0x201 <= m.arbitration_id <= 0x204]
    assert rpdo == [0, 0, 0, 0]
    # Recovery: fault reset (rising edge of bit 7), EMCY error reset, back to INACTIVE and re-enable.
    r.drives.fault_reset()
    assert r.drives.state == DriveState.INACTIVE and not r.drives.feedback.fault.any()
    assert r.emu.node(2).state == S402.SWITCH_ON_DISABLED and r.emu.node(2).error_code == 0
    r.drives.activate()
    r.cycle([0.05] * 4)
    assert r.drives.state == DriveState.ACTIVE


@pytest.mark.parametrize("count", [1, 2, 3])
def test_dropped_tpdos_stale_then_timeout_at_n_cycles(rig, count):
    r = rig(tpdo_timeout_cycles=3).up()
    r.cycle([0.0] * 4)
    r.faults.drop_tpdo(4, count)
    r.cycle([0.0] * 4)                       # the SYNC whose TPDO of node 4 is dropped
    stale = []
    for _ in range(count + 1):
        fb = r.cycle([0.0] * 4)
        stale.append(int(fb.stale[3]))
        if r.drives.state == DriveState.FAULT:
            break
    if count < 3:
        assert stale == list(range(1, count + 1)) + [0]     # visible at once, recovers, no fault
        assert r.drives.state == DriveState.ACTIVE
        assert "tpdo_missed" in _event_codes(r.drives) and "timeout" not in _event_codes(r.drives)
    else:
        assert stale == [1, 2, 3] and r.drives.state == DriveState.FAULT
        assert r.drives.feedback.fault.tolist() == [False, False, False, True]
        assert "timeout" in _event_codes(r.drives)


def test_late_tpdo_shows_stale_for_one_cycle(rig):
    r = rig().up()
    r.cycle([0.0] * 4)
    r.faults.delay_tpdo(1, 1)
    r.cycle([0.0] * 4)
    fb = r.cycle([0.0] * 4)
    assert fb.stale.tolist() == [1, 0, 0, 0]
    fb = r.cycle([0.0] * 4)                  # the late frame and the on-time one arrive; newest wins
    assert fb.stale.tolist() == [0, 0, 0, 0]
    assert fb.angle[0] == round(r.plant.encoder_angles()[0] * r.dcfg.counts_per_rev / (2 * math.pi)) \
        * 2 * math.pi / r.dcfg.counts_per_rev
    assert r.drives.state == DriveState.ACTIVE


def test_bus_silence_faults_every_drive_after_n_cycles(rig):
    r = rig(tpdo_timeout_cycles=2).up()
    r.cycle([0.0] * 4)
    r.faults.silence(None, 10)
    r.cycle([0.0] * 4)
    fb = r.cycle([0.0] * 4)
    assert fb.stale.tolist() == [1, 1, 1, 1] and r.drives.state == DriveState.ACTIVE
    fb = r.cycle()
    assert fb.fault.all() and r.drives.state == DriveState.FAULT
    assert _event_codes(r.drives).count("timeout") == 4


def test_heartbeat_loss_detected_within_two_cycles_of_consumer_time(rig):
    r = rig(tpdo_timeout_cycles=10_000, heartbeat_producer=0.02, heartbeat_consumer=0.05).up()
    last_hb = None
    for c in range(200):
        if c == 20:
            r.faults.silence(3)               # node 3 falls silent (no TPDO, no heartbeat)
        r.cycle([0.0] * 4)
        if any(m.arbitration_id == 0x703 for m in r.frames()):
            last_hb = r.clock.t
        if r.drives.state == DriveState.FAULT:
            break
    detected = r.clock.t
    assert last_hb is not None and detected - last_hb > 0.05
    assert detected - last_hb <= 0.05 + 2 * TS
    assert r.drives.feedback.fault.tolist() == [False, False, True, False]
    assert "heartbeat_lost" in _event_codes(r.drives)


def test_nmt_state_change_is_reported_as_heartbeat_fault(rig):
    r = rig().up()
    r.listener.send(can.Message(arbitration_id=0, data=[0x02, 1], is_extended_id=False))   # NMT stop node 1
    for _ in range(60):
        r.cycle([0.0] * 4)
        if r.drives.state == DriveState.FAULT:
            break
    assert r.drives.feedback.fault.tolist() == [True, False, False, False]
    assert "heartbeat_lost" in _event_codes(r.drives)


class RefusingBus:
    """A real virtual bus whose ``send`` raises ``CanOperationError`` (a full transmit buffer) for the
    frames ``refuse(msg)`` picks while ``refuse`` is set."""

    def __init__(self, channel):
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.refuse = None

    def send(self, msg, timeout=None):
        if self.refuse is not None and self.refuse(msg):
            raise can.CanOperationError(f"transmit buffer full (frame 0x{msg.arbitration_id:03X})")
        self.inner.send(msg, timeout)

    def recv(self, timeout=None):
        return self.inner.recv(timeout)

    def shutdown(self):
        self.inner.shutdown()

    def __getattr__(self, name):                # the rest of the bus API (canopen's network reads channel_info)
        return getattr(self.inner, name)


def _tpdo_of(r, i):
    """A TPDO1 payload as drive ``i`` would send it now (OPERATION ENABLED, its encoder count)."""
    count = round(r.plant.encoder_angles()[i] * r.dcfg.counts_per_rev / (2 * math.pi))
    return struct.pack("<Hih", STATUSWORD[S402.OPERATION_ENABLED], count, 0)


@pytest.mark.parametrize("foreign", ["extended", "error", "remote"])
def test_frames_that_are_not_canopen_data_frames_are_no_drive_sample(rig, foreign):
    """A 29-bit frame, an error frame or a remote request with a drive's TPDO1 identifier is not its
    TPDO: the silent drive times out after tpdo_timeout_cycles as without them."""
    r = rig(tpdo_timeout_cycles=3).up()
    r.cycle([0.0] * 4)
    r.faults.silence(1, None)
    stale = []
    for _ in range(4):                                       # the first read still has node 1's TPDO
        frame = {"extended": can.Message(arbitration_id=0x181, data=_tpdo_of(r, 0), is_extended_id=True),
                 "error": can.Message(arbitration_id=0x181, data=_tpdo_of(r, 0), is_error_frame=True,
                                      is_extended_id=False),
                 "remote": can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False)}
        r.listener.send(frame[foreign])
        stale.append(int(r.cycle([0.0] * 4).stale[0]))
    assert stale == [0, 1, 2, 3] and r.drives.state == DriveState.FAULT
    assert r.drives.feedback.fault.tolist() == [True, False, False, False]
    assert "timeout" in _event_codes(r.drives)


def test_frames_of_a_wrong_length_are_no_sample_and_raise_nothing(rig):
    """A TPDO1 of 4 bytes is no sample (the drive is missing, the event names the length); an EMCY too
    short for its error code faults the drive (it may report an error); an empty heartbeat counts
    for nothing. read() raises for none of them."""
    r = rig().up()
    r.cycle([0.0] * 4)
    r.faults.silence(1, 1)                                  # node 1's own TPDO of the next SYNC missing
    r.cycle([0.0] * 4)
    r.listener.send(can.Message(arbitration_id=0x181, data=_tpdo_of(r, 0)[:4], is_extended_id=False))
    r.listener.send(can.Message(arbitration_id=0x703, data=b"", is_extended_id=False))
    fb = r.cycle([0.0] * 4)
    assert fb.stale.tolist() == [1, 0, 0, 0] and r.drives.state == DriveState.ACTIVE
    assert any(code == "tpdo_missed" and "4 bytes" in text for _t, code, text in r.drives.events)
    r.listener.send(can.Message(arbitration_id=0x082, data=b"\x10\x23", is_extended_id=False))
    fb = r.cycle([0.0] * 4)
    assert r.drives.state == DriveState.FAULT and fb.fault.tolist() == [False, True, False, False]
    assert any(code == "emcy" and "2 bytes" in text for _t, code, text in r.drives.events)


def _error_frame(ident, data):
    return can.Message(arbitration_id=ident, data=bytes(data), is_error_frame=True, is_extended_id=False)


def test_bus_off_faults_every_drive_and_other_bus_errors_are_information(rig):
    """SocketCAN's error frames (the socketcan interface; here its frames on the virtual bus): any error
    frame is an information event at most once a second of the master's clock (a sick bus sends
    thousands), bus-off faults every drive in the read that sees it."""
    r = rig(bus=RefusingBus, interface="socketcan").up()
    r.cycle([0.0] * 4)
    for _ in range(3):                                       # BUSERROR | CRTL, TX error passive: noted once
        r.listener.send(_error_frame(0x084, [0, 0x20, 0, 0, 0, 0, 0, 0]))
        r.cycle([0.0] * 4)
    r.listener.send(_error_frame(0x088, [0, 0, 0, 0, 0, 0, 0, 0]))   # another class within the second: not noted
    r.cycle([0.0] * 4)
    infos = [text for _t, code, text in r.drives.events if code == "info" and "error frame" in text]
    assert infos == ["CAN error frame 0x084 (data[1] 0x20)"] and r.drives.state == DriveState.ACTIVE
    for _ in range(int(round(1.0 / TS))):                    # a second later: noted again
        r.cycle([0.0] * 4)
    r.listener.send(_error_frame(0x088, [0, 0, 0, 0, 0, 0, 0, 0]))
    r.cycle([0.0] * 4)
    infos = [text for _t, code, text in r.drives.events if code == "info" and "error frame" in text]
    assert infos[1:] == ["CAN error frame 0x088 (data[1] 0x00)"] and r.drives.state == DriveState.ACTIVE
    r.listener.send(_error_frame(0x044, bytes(8)))           # CRTL | BUSOFF
    fb = r.cycle([0.0] * 4)
    assert r.drives.state == DriveState.FAULT and fb.fault.all()
    assert [text for _t, code, text in r.drives.events if code == "fault"] == [
        "CAN bus off (error frame class 0x044): no frame reaches the drives"]


def test_an_error_frame_of_another_interface_is_information_only(rig):
    """Other interfaces' error frames carry identifiers of their own: never read as SocketCAN's bus-off."""
    r = rig().up()                                           # interface: virtual
    r.cycle([0.0] * 4)
    r.listener.send(_error_frame(0x044, bytes(8)))
    fb = r.cycle([0.0] * 4)
    assert r.drives.state == DriveState.ACTIVE and not fb.fault.any()
    assert any(code == "info" and text.startswith("CAN error frame 0x044") for _t, code, text in r.drives.events)


def test_a_quick_stop_sends_every_frame_it_can_and_a_failed_one_faults_the_set(rig):
    """One drive's RPDO refused by the bus: the others still get the quick stop and the SYNC latches it;
    quick_stop raises, the set is FAULT (no write until fault_reset and activate); the next read's
    frames carry the refused drive's stop."""
    r = rig(bus=RefusingBus).up()
    r.cycle([0.2] * 4)
    r.clock.t += TS
    r.drives.read()                                          # between read and write, as the supervisor trips
    r.frames()
    r.bus.refuse = lambda msg: msg.arbitration_id == 0x202
    with pytest.raises(can.CanOperationError):
        r.drives.quick_stop()
    r.bus.refuse = None
    sent = r.frames()[:4]                                    # (then the drives' answers to the SYNC)
    assert [m.arbitration_id for m in sent] == [0x201, 0x203, 0x204, 0x080]
    assert all(struct.unpack(RPDO, bytes(m.data))[:2] == (0x0002, 0) for m in sent[:3])
    assert r.drives.state == DriveState.FAULT
    assert any(code == "fault" and "quick stop failed" in text for _t, code, text in r.drives.events)
    with pytest.raises(DriveStateError):
        r.drives.write(np.full(4, 0.2))
    for _ in range(3):
        r.cycle()
    assert all(r.emu.node(n).state in (S402.QUICK_STOP_ACTIVE, S402.SWITCH_ON_DISABLED) for n in r.dcfg.node_ids)
    assert not r.plant.applied_torque.any()


def test_encoder_noise_burst_detected_as_implausible_step(rig):
    r = rig().up()
    r.cycle([0.0] * 4)
    r.faults.encoder_noise(2, amplitude=0.1, count=3)
    r.cycle([0.0] * 4)
    fb = r.cycle([0.0] * 4)
    assert r.drives.state == DriveState.FAULT and fb.fault.tolist() == [False, True, False, False]
    assert any("encoder jump" in text for _t, code, text in r.drives.events if code == "fault")


# ----------------------------------------------------------------------------- configuration errors
def test_bitrate_check_rejects_impossible_period():
    cfg = config.default()
    d = dataclasses.replace(cfg.drives, backend="canopen402")
    # worst-case bits of one cycle from the frame formula: SYNC, 4 x (RPDO1 + TPDO1), the heartbeats' share
    rpdo, tpdo = ob.pdo_struct(ob.RPDO1_MAPPING).size, ob.pdo_struct(ob.TPDO1_MAPPING).size
    assert (rpdo, tpdo) == (5, 8)
    hb = 4 * 0.002 / d.heartbeat_producer
    bits = frame_bits(0) + 4 * (frame_bits(rpdo) + frame_bits(tpdo)) + hb * frame_bits(1)
    assert bits / 1e6 / 0.001 > d.bus_load_max            # ~1 ms of frames: a 1 ms period cannot carry them
    with pytest.raises(BusConfigError) as exc:
        CiA402DriveSet(d, period=0.001, torque_limit=1.0)
    assert "loop.period" in str(exc.value) and "drives.bitrate" in str(exc.value)
    with pytest.raises(BusConfigError):
        CiA402DriveSet(dataclasses.replace(d, bitrate=250_000), period=0.002, torque_limit=1.0)
    ok = CiA402DriveSet(d, period=0.002, torque_limit=1.0)
    assert ok.budget.bits == pytest.approx(bits) and ok.budget.frames == pytest.approx(9 + hb)
    assert ok.budget.load == pytest.approx(bits / 1e6 / 0.002) and ok.budget.load < d.bus_load_max


def test_rated_torque_mismatch_is_a_config_error(rig):
    r = rig()
    r.drives.cfg = dataclasses.replace(r.dcfg, rated_torque=0.3)
    with pytest.raises(ConfigError) as exc:
        r.drives.configure()
    assert exc.value.key == "drives.rated_torque" and "250" in str(exc.value)


def test_missing_node_times_out_at_configure():
    cfg = config.default()
    d = dataclasses.replace(cfg.drives, backend="canopen402", channel=f"m-{uuid.uuid4().hex}", boot_timeout=0.2)
    drives = CiA402DriveSet(d, period=TS, torque_limit=1.0)
    with pytest.raises(DriveTimeoutError) as exc:
        drives.configure()
    assert "node 1" in str(exc.value) and "drives.boot_timeout" in str(exc.value)
    drives.shutdown()
    drives.shutdown()


def test_activate_fails_cleanly_on_faulted_drive(rig):
    r = rig().up(activate=False)
    r.faults.drive_fault(1)                 # strikes at the first SYNC of the enable sequence
    with pytest.raises(DriveFaultError) as exc:
        r.drives.activate()
    assert "EMCY" in str(exc.value) and r.drives.state == DriveState.INACTIVE


# ----------------------------------------------------------------------------- drive-side self-protection
SOD = STATUSWORD[S402.SWITCH_ON_DISABLED]


def _emcys(frames):
    return {m.arbitration_id - 0x80: struct.unpack(EMCY, bytes(m.data)) for m in frames
            if 0x81 <= m.arbitration_id <= 0x84}


def _running(r, cycles=5):
    """Enabled drives after a few cycles of torque; returns the own-clock time of the last RPDO / SYNC."""
    for _ in range(cycles):
        r.cycle([0.05] * 4)
    r.frames()
    return r.clock.t            # inline: the drives received the last write's RPDOs and SYNC at this time


def test_rpdo_timeout_quick_stops_the_drives_by_themselves(rig):
    """No RPDO within the RPDO1 event timer (drives.command_timeout) while OPERATION ENABLED: each drive
    quick-stops (0x6007 = 3), ends in SWITCH ON DISABLED (0x605A = 2), zero torque, EMCY 0x8250.
    Inline emulation checks its timers when polled: the test polls as a silent master's drives would."""
    r = rig().up()
    t_last = _running(r)
    timeout = r.dcfg.command_timeout
    r.clock.t = t_last + timeout - 1e-6
    r.emu.poll()
    assert not _emcys(r.frames()) and all(r.emu.node(n).state == S402.OPERATION_ENABLED for n in r.dcfg.node_ids)
    r.clock.t = t_last + timeout + 1e-6
    r.emu.poll()
    emcy = _emcys(r.frames())
    assert emcy == {n: (0x8250, 0x11, SOD) for n in r.dcfg.node_ids}
    for n in r.dcfg.node_ids:
        d = r.emu.node(n)
        assert d.state == S402.SWITCH_ON_DISABLED and d.torque_command() == 0.0 and d.error_code == 0x8250
    assert [(nid, code) for _t, nid, code, _ in r.emu.reactions] == [(n, 0x8250) for n in r.dcfg.node_ids]
    r.emu.poll()
    assert not _emcys(r.frames())                          # one reaction: monitoring disarmed until an RPDO
    # the master learns it from the EMCYs at its next read, and can bring the drives back
    r.cycle()
    assert r.drives.state == DriveState.FAULT
    assert any("0x8250" in text and "RPDO timeout" in text for _t, code, text in r.drives.events if code == "emcy")
    r.drives.fault_reset()
    r.drives.activate()
    assert all(r.emu.node(n).state == S402.OPERATION_ENABLED and r.emu.node(n).error_code == 0
               for n in r.dcfg.node_ids)
    assert set(_emcys(r.frames()).values()) == {(0, 0, STATUSWORD[S402.READY_TO_SWITCH_ON])}   # error reset
    r.cycle([0.05] * 4)
    assert r.drives.state == DriveState.ACTIVE


def test_sync_timeout_while_rpdos_still_arrive(rig):
    """RPDOs without SYNC are never applied (synchronous RPDO): the drives react with EMCY 0x8100."""
    r = rig().up()
    t_last = _running(r)
    counter = r.drives._out.counter
    while r.clock.t < t_last + r.dcfg.command_timeout:
        r.clock.t += TS
        counter = (counter + 1) % 256
        for n in r.dcfg.node_ids:
            r.listener.send(can.Message(arbitration_id=0x200 + n, data=struct.pack(RPDO, 0x0F, 200, counter),
                                        is_extended_id=False))
        r.emu.poll()
        if r.clock.t < t_last + r.dcfg.command_timeout:
            assert not _emcys(r.frames())
    emcy = _emcys(r.frames())
    assert emcy == {n: (0x8100, 0x11, SOD) for n in r.dcfg.node_ids}
    assert r.plant.applied_torque.tolist() == [0.05] * 4       # the last applied torque: no SYNC, no plant step


@pytest.mark.parametrize("changing", [False, True])
def test_stuck_master_cycle_counter_quick_stops_after_liveness_cycles(rig, changing):
    """A SYNC producer running on while the master's cycles stop: RPDOs repeat with the same counter
    (0x2000). liveness_cycles consecutive SYNCs with an unchanged counter -> quick stop + EMCY 0xFF01."""
    r = rig().up()
    _running(r)
    counter = r.drives._out.counter
    limit = r.dcfg.liveness_cycles
    torques = []
    for k in range(1, 3 * limit):
        r.clock.t += TS
        if changing:
            counter = (counter + 1) % 256
        for n in r.dcfg.node_ids:
            r.listener.send(can.Message(arbitration_id=0x200 + n, data=struct.pack(RPDO, 0x0F, 200, counter),
                                        is_extended_id=False))
        r.listener.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        r.emu.poll()
        torques.append(r.plant.applied_torque[0])
        emcy = _emcys(r.frames())
        if changing or k < limit:
            assert not emcy and r.emu.node(1).state == S402.OPERATION_ENABLED
        elif k == limit:
            assert emcy == {n: (0xFF01, 0x11, SOD) for n in r.dcfg.node_ids}
            assert all(r.emu.node(n).state == S402.SWITCH_ON_DISABLED for n in r.dcfg.node_ids)
    if changing:
        assert torques == [0.05] * len(torques)
    else:                       # torque off from the SYNC that trips the limit
        assert torques[:limit - 1] == [0.05] * (limit - 1) and not any(torques[limit - 1:])


@pytest.mark.parametrize("option, state", [(0, S402.OPERATION_ENABLED), (1, S402.FAULT),
                                           (2, S402.SWITCH_ON_DISABLED), (3, S402.SWITCH_ON_DISABLED)])
def test_abort_connection_option_code_selects_the_reaction(rig, option, state):
    r = rig().up()
    for n in r.dcfg.node_ids:
        d = r.emu.node(n)
        d.local.set_data(ob.ABORT_CONNECTION, 0, struct.pack("<h", option))
        d.reload()
        assert d.abort_option == option
    t_last = _running(r)
    r.clock.t = t_last + r.dcfg.command_timeout + 1e-6
    r.emu.poll()                                   # RPDO timeout: every option reports it
    assert {code for code, _reg, _sw in _emcys(r.frames()).values()} == {0x8250}
    r.clock.t += 1.5 * TS
    r.emu.poll()                                   # option 1: the fault reaction ends one cycle period later
    assert all(r.emu.node(n).state == state for n in r.dcfg.node_ids)
    if option == 0:                                # still enabled: the next RPDO ends the error
        r.listener.send(can.Message(arbitration_id=0x201, data=struct.pack(RPDO, 0x0F, 0, 7), is_extended_id=False))
        r.emu.poll()
        assert _emcys(r.frames()) == {1: (0, 0, STATUSWORD[S402.OPERATION_ENABLED])}
        assert r.emu.node(1).error_code == 0 and r.emu.node(2).error_code == 0x8250


def test_drive_timeouts_in_thread_mode_run_on_their_own_clock():
    """Emulated drives served by their own thread (real clock): the master stops cycling and every drive
    quick-stops by itself, never before drives.command_timeout after the last RPDO it received (bus
    timestamps), with its EMCY. How late it acts beyond the timeout is the host's wake-up latency, not
    the drive's logic: the test allows a generous half timeout (the master never resumes, so any
    reaction is the drive's own); the one-period target is measured by
    benchmarks/bench_drive_reaction.py. As root the thread runs SCHED_FIFO, as a drive's firmware is
    hard real-time."""
    cfg, reactions = silent_master_reactions(20 if os.geteuid() == 0 else 0)
    timeout = cfg.drives.command_timeout
    assert [r.node_id for r in reactions] == list(cfg.drives.node_ids)
    for r in reactions:
        assert r.emcy == (0x8250, 0x11, SOD), r
        assert timeout <= r.delay <= 1.5 * timeout, r


def test_deadlines_run_from_the_frames_receive_timestamps():
    """With the real clock the RPDO1 deadline runs from when the frame reached the bus (its receive
    timestamp), not from when the drives got round to it; a timestamp older than a wall-clock step
    could explain counts as now; with a simulated clock the handling time counts. (The sending
    virtual bus keeps the timestamps the test gives its frames.)"""
    cfg = config.default()
    for clock in (time.monotonic, Clock()):
        channel = f"m-{uuid.uuid4().hex}"
        master = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        emu = Emulated402Drives(build_plant(cfg), channel=channel, node_ids=(1,), clock=clock)
        try:
            assert emu.rx_timestamps is (clock is time.monotonic)
            master.send(can.Message(arbitration_id=0x000, data=[0x01, 0], is_extended_id=False,
                                    timestamp=time.time()))                        # NMT start
            emu.poll()
            assert emu.node(1).nmt == 5
            for age in (0.01, 0.5):       # a frame queued for 10 ms; a "500 ms old" one = a clock step
                mono, wall = time.monotonic(), time.time()
                master.send(can.Message(arbitration_id=0x201, data=bytes(3), is_extended_id=False,
                                        timestamp=wall - age))                     # power-on RPDO1
                handled = clock()
                emu.poll()
                t_rpdo = emu.node(1).t_rpdo
                if clock is not time.monotonic:
                    assert t_rpdo == handled
                elif age < 0.05:
                    assert abs(t_rpdo - (mono - age)) < 0.002
                else:
                    assert t_rpdo >= handled
        finally:
            emu.close()
            master.shutdown()
    given = can.Bus(interface="virtual", channel=f"m-{uuid.uuid4().hex}")
    emu = Emulated402Drives(build_plant(cfg), channel="unused", bus=given, node_ids=(1,))
    assert not emu.rx_timestamps                                # an unknown bus: its timestamps are not trusted
    emu.close()


def test_a_quick_stop_whose_sync_is_refused_leaves_no_sync_pending(rig):
    """The SYNC of a quick stop refused: the next read sends its own (the drives answer it), instead of
    waiting for the feedback of a SYNC that never went out."""
    r = rig(bus=RefusingBus).up()
    r.cycle([0.2] * 4)
    r.clock.t += TS
    r.drives.read()                                          # no SYNC pending: the stop brings its own
    r.bus.refuse = lambda msg: msg.arbitration_id == 0x080
    with pytest.raises(can.CanOperationError):
        r.drives.quick_stop()
    r.bus.refuse = None
    fb = r.cycle()
    assert fb.stale.tolist() == [0, 0, 0, 0] and r.drives.state == DriveState.FAULT
    assert all(r.emu.node(n).state == S402.QUICK_STOP_ACTIVE for n in r.dcfg.node_ids)
