"""The CiA 402 master's parts without a bus: the cyclic codec on bare frames, fault detection as a
pure function, the backend registry and the wiring of DriveSet.open."""
from __future__ import annotations

import dataclasses
import math
import struct

import can
import numpy as np
import pytest

import drivers
from drivers.base import EV_EMCY, EV_FAULT, EV_HEARTBEAT, EV_INFO, EV_MISSED, EV_TIMEOUT, DriveSet, DriveState
from drivers.base import DriveWiring, Feedback
from drivers.canopen402 import CiA402DriveSet
from drivers.canopen402 import objects as ob
from drivers.canopen402.bus import frame_bits
from drivers.canopen402.codec import CommandFrames, FeedbackDecoder, nmt_frame
from drivers.canopen402.faults import FaultLimits, Finding, detect
from drivers.canopen402.state402 import S402, STATUSWORD
from drivers.registry import BACKENDS
from drivers.settings import DrivesConfig
from rtctrl.errors import BusConfigError, DriveError
from sim_hw.sim_drive import SimDriveSet

NODES = (1, 2, 3, 4)
TS = 0.002
CPR = 1_048_576
RATED = 0.25
OE = STATUSWORD[S402.OPERATION_ENABLED]


def _frame(cob_id, data):
    """A CANopen frame (11-bit identifier; python-can's default is a 29-bit one)."""
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)


def _tpdo(node, sw, counts, torque=0):
    return _frame(0x180 + node, struct.pack("<Hih", sw, counts, torque))


def _decoder(clock=lambda: 0.0):
    fb = Feedback(4)
    return fb, FeedbackDecoder(NODES, fb, counts_per_rev=CPR, rated_torque=RATED, period=TS, clock=clock)


def _cycle(dec, frames):
    dec.begin()
    for m in frames:
        dec.decode(m)
    dec.end()
    return dec.samples


LIMITS = FaultLimits(NODES, TS, max_velocity=20.0, tpdo_timeout_cycles=3, heartbeat_consumer=0.25)


# ----------------------------------------------------------------------------- codec
def test_command_frames_pack_rpdo1_and_sync():
    out = CommandFrames(NODES, rated_torque=RATED, sync_cob_id=0x80)
    out.set_controlword(0x000F)
    out.set_torque(np.array([0.1, -0.05, 0.0123, -0.2]))
    frames = out.pack()
    assert [m.arbitration_id for m in frames] == [0x201, 0x202, 0x203, 0x204]
    # controlword, target torque (permille of the rated torque), master cycle counter (+1 per pack)
    assert [struct.unpack("<HhB", bytes(m.data)) for m in frames] == [(0x0F, 400, 1), (0x0F, -200, 1),
                                                                       (0x0F, 49, 1), (0x0F, -800, 1)]
    assert out.pack()[0] is frames[0]                    # preallocated, packed in place
    out.zero_torque()
    assert [struct.unpack("<HhB", bytes(m.data))[1:] for m in out.pack()] == [(0, 3)] * 4
    out.counter = 255
    assert {bytes(m.data)[4] for m in out.pack()} == {0}  # u8: wraps around
    assert out.sync.arbitration_id == 0x80 and out.sync.dlc == 0
    nmt = nmt_frame(0x80)
    assert (nmt.arbitration_id, bytes(nmt.data)) == (0x000, bytes([0x80, 0]))


def test_decoder_scales_tpdo_and_differences_velocity():
    fb, dec = _decoder()
    q = 2 * math.pi / CPR
    counts = [100, 130, 170, 220]                        # drive 1: accelerating
    for k, c in enumerate(counts):
        s = _cycle(dec, [_tpdo(n, OE, c * n, 40) for n in NODES])
        assert s.fresh == [True] * 4 and not fb.stale.any()
        if k == 0:
            assert math.isnan(s.step[0])                 # no previous sample: no step, no velocity
    assert fb.angle[0] == 220 * q and fb.torque[0] == 40 * RATED / 1000 and fb.status[0] == OE
    assert fb.velocity[0] == pytest.approx((3 * 220 - 4 * 170 + 130) * q / (2 * TS))
    assert s.step[0] == pytest.approx(50 * q) and s.gap[0] == 1
    # drive 2 misses one cycle: stale, then a first-order difference over the two-period gap
    s = _cycle(dec, [_tpdo(n, OE, 300 * n) for n in NODES if n != 2])
    assert fb.stale.tolist() == [0, 1, 0, 0] and math.isnan(s.step[1])
    s = _cycle(dec, [_tpdo(n, OE, 400 * n) for n in NODES])
    assert fb.stale[1] == 0 and s.gap[1] == 2
    assert fb.velocity[1] == pytest.approx((800 - 440) * q / (2 * TS))


def test_decoder_collects_heartbeat_and_emcy_in_arrival_order():
    now = [5.0]
    fb, dec = _decoder(lambda: now[0])
    s = _cycle(dec, [_frame(0x083, struct.pack("<HB5x", 0x2310, 3)),
                     _frame(0x701, [5]),
                     _frame(0x123, [1, 2]),          # not ours: ignored
                     _frame(0x083, bytes(8))])
    assert s.notices == [(1, 2, 0x2310, 3), (0, 0, 5, 0), (1, 2, 0, 0)]
    assert s.hb_seen == [5.0, 0.0, 0.0, 0.0]
    assert _cycle(dec, []).notices == []


# ----------------------------------------------------------------------------- detection (pure)
def _healthy(dec, cycles=2):
    for _ in range(cycles):
        _cycle(dec, [_tpdo(n, OE, 1000 * n) for n in NODES])
    return dec.samples


def test_healthy_cycle_finds_nothing_and_detect_changes_nothing():
    fb, dec = _decoder()
    s = _healthy(dec)
    faulted = np.zeros(4, dtype=bool)
    assert detect(s, faulted, 0.1, True, LIMITS) == []
    # every check fires for drive 3 (fresh, faulted statusword, heartbeat too old): one finding only
    fb.status[2] = STATUSWORD[S402.FAULT]
    before = (s.fresh[:], s.step[:], s.hb_seen[:], fb.status.copy())
    found = detect(s, faulted, 1.0, True, LIMITS)
    assert [(f.drive, f.code) for f in found] == [(0, EV_HEARTBEAT), (1, EV_HEARTBEAT), (2, EV_FAULT),
                                                  (3, EV_HEARTBEAT)]
    assert not faulted.any() and (s.fresh, s.step, s.hb_seen) == before[:3] and (fb.status == before[3]).all()


@pytest.mark.parametrize("case", ["fault_bit", "left_oe", "left_oe_disabled", "encoder_jump", "jump_over_gap"])
def test_fresh_sample_checks(case):
    fb, dec = _decoder()
    _healthy(dec)
    enabled, expect = True, None
    counts = [1000 * n for n in NODES]
    if case == "fault_bit":
        sw = STATUSWORD[S402.FAULT_REACTION_ACTIVE]
        expect = (EV_FAULT, "node 2 in FAULT_REACTION_ACTIVE (statusword 0x021F)")
    elif case in ("left_oe", "left_oe_disabled"):
        sw = STATUSWORD[S402.QUICK_STOP_ACTIVE]
        enabled = case == "left_oe"
        if enabled:
            expect = (EV_FAULT, "node 2 left OPERATION ENABLED: QUICK_STOP_ACTIVE (statusword 0x0217)")
    else:
        sw = OE
        step = round(LIMITS.max_step / (2 * math.pi / CPR)) + 2           # just above the plausible step
        if case == "jump_over_gap":                                        # the limit scales with the gap
            _cycle(dec, [_tpdo(n, OE, counts[n - 1]) for n in NODES if n != 2])
        counts[1] += step
        if case == "encoder_jump":
            expect = (EV_FAULT, "encoder jump")
    s = _cycle(dec, [_tpdo(n, sw if n == 2 else OE, counts[n - 1]) for n in NODES])
    found = detect(s, np.zeros(4, dtype=bool), 0.0, enabled, LIMITS)
    if expect is None:
        assert found == []
    else:
        assert len(found) == 1 and found[0].drive == 1 and found[0].code == expect[0] and found[0].fault
        assert expect[1] in found[0].text


def test_missing_tpdo_first_miss_then_timeout():
    fb, dec = _decoder()
    _healthy(dec)
    got = []
    for _ in range(4):
        s = _cycle(dec, [_tpdo(n, OE, 1000 * n) for n in NODES if n != 4])
        got.append([(f.drive, f.code, f.fault) for f in detect(s, np.zeros(4, dtype=bool), 0.0, True, LIMITS)])
    assert got == [[(3, EV_MISSED, False)], [], [(3, EV_TIMEOUT, True)], []]


def test_frame_notices_in_order_and_a_drive_faults_once():
    fb, dec = _decoder()
    _healthy(dec)
    s = _cycle(dec, [_frame(0x701, [4]),                   # NMT stopped
                     _frame(0x081, struct.pack("<HB5x", 0x2310, 3)),
                     _frame(0x702, [5]),
                     _frame(0x083, bytes(8)),                # EMCY error reset
                     _tpdo(1, STATUSWORD[S402.FAULT], 1000), _tpdo(2, OE, 2000), _tpdo(3, OE, 3000),
                     _tpdo(4, OE, 4000)])
    found = detect(s, np.array([False, False, False, True]), 0.0, True, LIMITS)
    assert found == [
        Finding(0, EV_HEARTBEAT, "node 1 NMT state 4 (not operational)", True),
        Finding(0, EV_EMCY, "node 1 EMCY error code 0x2310 register 0x03 (continuous over-current)", True),
        Finding(2, EV_INFO, "node 3 EMCY error reset", False),
    ]                                                   # node 1's statusword fault: already faulted


def test_fault_limits_of_settings():
    d = DrivesConfig()
    lim = FaultLimits.of(d, 0.004)
    assert lim.node_ids == d.node_ids and lim.max_step == pytest.approx(d.max_velocity * 0.004)
    assert (lim.tpdo_timeout_cycles, lim.heartbeat_consumer) == (d.tpdo_timeout_cycles, d.heartbeat_consumer)


# ----------------------------------------------------------------------------- registry and wiring
def test_backend_choices_come_from_the_registry():
    field = next(f for f in dataclasses.fields(DrivesConfig) if f.name == "backend")
    assert field.metadata["choices"] == tuple(BACKENDS) == ("sim", "canopen402")
    assert drivers.backend_class("sim") is SimDriveSet and drivers.backend_class("canopen402") is CiA402DriveSet


class _Closable:
    def __init__(self):
        self.closed = 0

    def close(self):
        self.closed += 1


class _Plant:
    applied_torque = np.zeros(4)

    def encoder_angles_into(self, out):
        out[:] = 0.0

    def drive_velocities_into(self, out):
        out[:] = 0.0

    def step(self, u):
        pass


def test_open_drives_wires_the_sim_backend():
    owned = _Closable()
    drives = drivers.open_drives(DrivesConfig(), DriveWiring(period=TS, torque_limit=0.5, plant_factory=_Plant,
                                                             owned=(owned,)))
    assert isinstance(drives, SimDriveSet) and drives.state == DriveState.UNCONFIGURED
    assert drives.torque_limit == 0.5 and drives.n == 4
    drives.configure()
    assert isinstance(drives.plant, _Plant)
    drives.shutdown()
    assert owned.closed == 1
    with pytest.raises(DriveError, match="plant_factory"):
        drivers.open_drives(DrivesConfig(), DriveWiring(period=TS, torque_limit=0.5))


def test_open_drives_wires_the_can_master_without_touching_the_bus():
    peer, bus = _Closable(), object()
    settings = DrivesConfig(backend="canopen402")
    drives = drivers.open_drives(settings, DriveWiring(period=TS, torque_limit=1.0, peer=peer, owned=(peer,),
                                                       bus=bus))
    assert isinstance(drives, CiA402DriveSet) and drives.state == DriveState.UNCONFIGURED
    assert (drives.period, drives.torque_limit, drives.owned) == (TS, 1.0, (peer,))
    drives.shutdown()                                    # never configured: no frame, the owned peer closed
    assert peer.closed == 1 and drives.state == DriveState.SHUTDOWN


def test_every_backend_implements_open():
    class Partial(DriveSet):
        _configure = _activate = _deactivate = _read = _write = _quick_stop = _fault_reset = _shutdown = None

    with pytest.raises(TypeError, match="open"):
        Partial(4, 1.0)


def test_out_of_range_values_raise_rtctrl_errors():
    with pytest.raises(BusConfigError):
        frame_bits(9)
    with pytest.raises(DriveError):
        ob.pdo_struct(((ob.CONTROLWORD, 0, 8),))
    with pytest.raises(DriveError):
        ob.pdo_struct(((ob.RATED_TORQUE, 0, 32),))
