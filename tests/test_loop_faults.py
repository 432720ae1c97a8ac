"""Injected drive faults on the HIL rig -> safety stop, observed on the CAN bus itself.

The rig is the real thing: the CiA 402 master (drivers.canopen402) and the
emulated drives (sim_hw.emulated402, stepped inline after each SYNC) on a
python-can virtual bus, faults from sim_hw.faults, all on one simulated clock
(the loop's), so heartbeat timing is deterministic. A third bus instance
listens to every frame: the test checks from the frames that the quick stop
(controlword 0x0002, zero torque) went to every drive before the next SYNC
after the cycle that detected the fault, and that the drives then report
not-enabled statuswords.
"""
from __future__ import annotations

import dataclasses
import uuid

import can
import pytest

from drivers.canopen402 import CiA402DriveSet
from drivers.canopen402.state402 import CW_QUICK_STOP
from rtctrl import config
from rtctrl.assembly import Assembly
from rtctrl.loop.clock import SimulatedClock
from rtctrl.loop.sinks import ArraySink
from rtctrl.record import SafetyCode
from sim_hw.emulated402 import Emulated402Drives
from sim_hw.faults import FaultInjector

N = 150            # cycles per run
AT = 60            # the fault is armed in cycle AT (it acts from SYNC_AT, sent by that cycle's write)


MARK = 0x6FF      # marker frame the test sends in cycle AT (an SDO request to absent node 127: ignored)


class Arming:
    """The real controller; in cycle AT's update (before its write) arms the fault and marks the bus."""

    def __init__(self, inner, arm, marker):
        self.inner, self.arm, self.marker = inner, arm, marker
        self.kind = inner.kind

    def reset(self, theta0, t0):
        self.inner.reset(theta0, t0)

    def elapse(self, periods):
        self.inner.elapse(periods)

    def update(self, k, fb, rec):
        if k == AT:
            self.marker.send(can.Message(arbitration_id=MARK, data=b"", is_extended_id=False))
            self.arm()
        return self.inner.update(k, fb, rec)


def _rig(arm, loop=(), **drives):
    cfg = config.load(None, ["controller.kind=computed_torque", "disturbance.enabled=false",
                             "trajectory.t_start=0.02", "trajectory.duration=0.3", "trajectory.t_end=0.4", *loop])
    dcfg = dataclasses.replace(cfg.drives, backend="canopen402", channel=f"loop-{uuid.uuid4().hex}", **drives)
    cfg = dataclasses.replace(cfg, drives=dcfg)
    clock = SimulatedClock(50.0)
    faults = FaultInjector(seed=4)
    listener = can.Bus(interface="virtual", channel=dcfg.channel)
    marker = can.Bus(interface="virtual", channel=dcfg.channel)
    parts = Assembly(cfg, N * cfg.loop.period)
    emu = Emulated402Drives(parts.plant(), channel=dcfg.channel, node_ids=dcfg.node_ids,
                            rated_torque=dcfg.rated_torque, counts_per_rev=dcfg.counts_per_rev,
                            heartbeat=dcfg.heartbeat_producer, max_torque=cfg.robot.u_max, faults=faults,
                            clock=clock.now)
    emu.start()
    drives = CiA402DriveSet(dcfg, period=cfg.loop.period, torque_limit=cfg.robot.u_max, peer=emu, owned=(emu,),
                            clock=clock.now)
    sink = ArraySink(N)
    try:
        res = parts.run(clock=clock, drives=drives, controller=Arming(parts.controller(), arm(faults), marker),
                        sinks=[sink])
    finally:
        drives.shutdown()
        marker.shutdown()
    frames = []
    while (msg := listener.recv(0.0)) is not None:
        frames.append(msg)
    listener.shutdown()
    return res, sink, frames, dcfg


def _quick_stop_index(frames, node_ids):
    """Index of the frame from which every node has got a quick-stop RPDO (controlword 0x0002, torque 0)."""
    pending = set(node_ids)
    for i, m in enumerate(frames):
        nid = m.arbitration_id - 0x200
        if nid in pending and int.from_bytes(m.data[0:2], "little") == CW_QUICK_STOP \
                and int.from_bytes(m.data[2:4], "little", signed=True) == 0:
            pending.discard(nid)
            if not pending:
                return i
    return None


def _syncs(frames):
    return sum(1 for m in frames if m.arbitration_id == 0x80)


FAULTS = {
    # name: (arm(faults), loop overrides, drives overrides, safety code, detection latency bound in cycles)
    "drive_fault": (lambda f: lambda: f.drive_fault(2), (), {}, SafetyCode.DRIVE_FAULT, 2),
    "encoder_spikes": (lambda f: lambda: f.encoder_noise(3, amplitude=0.5, count=3), (), {},
                       SafetyCode.DRIVE_FAULT, 2),
    # drivers' own TPDO timeout (drives.tpdo_timeout_cycles = 3) and the loop's stale rule (loop.stale_limit)
    "tpdo_drop": (lambda f: lambda: f.drop_tpdo(1, count=20), (), {}, SafetyCode.STALE_FEEDBACK, 3),
    "stale_feedback": (lambda f: lambda: f.drop_tpdo(1, count=20), ("loop.stale_limit=2",),
                       {"tpdo_timeout_cycles": 10}, SafetyCode.STALE_FEEDBACK, 3),
    # silent node: TPDO rules lifted so that the heartbeat consumer (0.05 s = 25 cycles) is what trips
    "heartbeat_loss": (lambda f: lambda: f.silence(4), ("loop.stale_limit=10000",),
                       {"tpdo_timeout_cycles": 10_000, "heartbeat_producer": 0.02, "heartbeat_consumer": 0.05},
                       SafetyCode.HEARTBEAT_LOST, 25 + 2),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_each_injected_fault_quick_stops_every_drive_within_two_cycles(name):
    arm, loop, drives, code, latency = FAULTS[name]
    res, sink, frames, dcfg = _rig(arm, loop, **drives)
    recs = sink.records
    assert res.reason == "safety" and res.safety == code, res.safety_text
    d = res.safety_cycle
    assert AT < d <= AT + latency
    assert recs["cycle"][-1] == d and recs["safety"][-1] == code and (recs["safety"][:-1] == 0).all()
    assert any(kind == "safety" for _, kind, _, _ in sink.events)
    # on the bus: cycle k's write ends with SYNC_k; the fault acts from SYNC_AT (after the marker). Cycle d
    # detects it in its read and must quick-stop every drive before any SYNC_d with a torque goes out.
    mark = next(i for i, m in enumerate(frames) if m.arbitration_id == MARK)
    q = _quick_stop_index(frames, dcfg.node_ids)
    assert q is not None and q > mark
    assert _syncs(frames[mark:q]) == d - AT
    # the next SYNC latches it: every drive still talking reports a not-enabled statusword (CiA 402)
    after = frames[q:]
    assert after and _syncs(after) >= 1
    talking = 0
    for nid in dcfg.node_ids:
        sws = [int.from_bytes(m.data[0:2], "little") for m in after if m.arbitration_id == 0x180 + nid]
        if sws:
            talking += 1
            assert sws[0] & 0x6F != 0x27, (nid, hex(sws[0]))       # not OPERATION ENABLED
    assert talking >= 3
    fresh = [i for i, n in enumerate(res.final["stale"]) if n == 0]
    assert len(fresh) >= 3 and all(res.final["torque"][i] == 0.0 for i in fresh)


def test_a_late_tpdo_is_not_a_fault():
    res, sink, frames, _ = _rig(lambda f: lambda: f.delay_tpdo(2, count=1))
    assert res.reason == "completed" and res.safety == SafetyCode.OK and len(sink.records) == N
    assert any(e[3] and e[3].get("code") == "tpdo_missed" for e in sink.events)
