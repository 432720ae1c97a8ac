"""Drive abstraction: lifecycle rules, the sim backend against the plant itself, registry, config checks,
and the bus budget against a bit-level CAN frame builder."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers import backend_class
from drivers.base import DriveState
from drivers.canopen402.bus import check_config, cycle_budget, frame_bits
from drivers.canopen402.state402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_QUICK_STOP,
                                         CW_SHUTDOWN, CW_SWITCH_ON, S402, STATUSWORD, command_towards,
                                         device_transition, state_of)
from rtctrl import config
from rtctrl.assembly import build_plant, open_drives
from rtctrl.errors import BusConfigError, ConfigError, DriveError, DriveStateError
from sim_hw.sim_drive import SimDriveSet


def _cfg():
    cfg = config.default()
    return dataclasses.replace(cfg, disturbance=dataclasses.replace(cfg.disturbance, enabled=False))


# ----------------------------------------------------------------------------- sim backend
def test_sim_backend_steps_the_plant_once_per_write():
    cfg = _cfg()
    drives = open_drives(cfg)
    assert isinstance(drives, SimDriveSet)
    reference = build_plant(cfg)                # an independent plant fed the same torques
    drives.configure()
    drives.activate()
    rng = np.random.default_rng(0)
    for k in range(20):
        fb = drives.read()
        assert np.array_equal(fb.angle, reference.encoder_angles())
        assert np.array_equal(fb.velocity, reference.drive_velocities())
        u = rng.uniform(-0.2, 0.2, 4)
        drives.write(u)
        reference.step(u)
        assert drives.plant.k == reference.k == k + 1
    drives.write(np.array([3.0, -3.0, 0.5, 0.0]))           # clipped to robot.u_max
    assert drives.plant.applied_torque.tolist() == [1.0, -1.0, 0.5, 0.0]
    k = drives.plant.k
    with pytest.raises(DriveError, match="non-finite torque"):
        drives.write(np.array([0.1, np.nan, 0.0, 0.0]))    # refused: clipping keeps NaN
    assert drives.plant.k == k and drives.state == DriveState.ACTIVE
    drives.shutdown()


def test_sim_drives_hold_a_command_only_until_their_command_timeout():
    """elapse(n) holds the last command, as real drives do, for at most drives.command_timeout;
    past it the drives quick-stop themselves (zero torque, EMCY, FAULT), like the CiA 402 drives."""
    from drivers.base import EV_EMCY

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, command_timeout=0.01))  # 5 periods
    drives = open_drives(cfg)
    assert drives.hold_periods == 5
    reference = build_plant(cfg)
    drives.configure()
    drives.activate()
    u = np.array([0.1, -0.05, 0.02, 0.0])
    drives.read()
    drives.write(u)
    drives.elapse(3)                            # within the timeout: held
    assert drives.state == DriveState.ACTIVE
    drives.elapse(4)                            # 1 + 3 held; the 5th is held, the other 3 are zero torque
    assert drives.state == DriveState.FAULT
    assert any(code == EV_EMCY and "command timeout" in text for _, code, text in drives.events)
    for torque in [u] * 5 + [np.zeros(4)] * 3:
        reference.step(torque)
    assert drives.plant.k == reference.k == 8
    assert np.array_equal(drives.plant.encoder_angles(), reference.encoder_angles())
    drives.shutdown()


def test_sim_read_without_write_lets_a_period_pass_with_zero_torque():
    drives = open_drives(_cfg())
    drives.configure()
    drives.read()
    assert drives.plant.k == 0                  # the first read samples the plant as built
    drives.read()
    drives.read()
    assert drives.plant.k == 2 and not drives.plant.applied_torque.any()
    assert state_of(int(drives.feedback.status[0])) == S402.SWITCH_ON_DISABLED
    drives.activate()
    assert state_of(int(drives.feedback.status[0])) == S402.OPERATION_ENABLED
    drives.shutdown()


def test_lifecycle_rules_sim():
    drives = open_drives(_cfg())
    assert drives.state == DriveState.UNCONFIGURED
    for call in (drives.read, lambda: drives.write(np.zeros(4)), drives.activate, drives.deactivate,
                 drives.fault_reset):
        with pytest.raises(DriveStateError):
            call()
    drives.quick_stop()                         # no-op before configure
    drives.configure()
    with pytest.raises(DriveStateError):
        drives.write(np.zeros(4))               # INACTIVE: feedback only
    drives.read()
    drives.activate()
    drives.read()
    drives.write(np.full(4, 0.1))
    drives.quick_stop()
    assert drives.state == DriveState.INACTIVE
    with pytest.raises(DriveStateError):
        drives.write(np.zeros(4))
    with pytest.raises(DriveStateError):
        drives.fault_reset()                    # only from FAULT
    drives.activate()
    drives.deactivate()
    drives.shutdown()
    drives.shutdown()
    assert drives.state == DriveState.SHUTDOWN
    with pytest.raises(DriveStateError):
        drives.read()
    transitions = [text for _t, code, text in drives.events if code == "state"]
    assert transitions == ["UNCONFIGURED -> INACTIVE", "INACTIVE -> ACTIVE", "ACTIVE -> INACTIVE",
                           "INACTIVE -> ACTIVE", "ACTIVE -> INACTIVE", "INACTIVE -> SHUTDOWN"]


def test_a_failed_quick_stop_leaves_the_set_in_fault_and_the_loop_reports_it():
    """A backend whose stop fails (the bus refuses it): quick_stop raises, the set is FAULT (the drives'
    state unknown: no write until fault_reset and activate) with an event; under the loop the trip is
    recorded with the stop's error and the run ends with the drives FAULT, not ACTIVE."""
    from drivers.base import DriveWiring
    from rtctrl.assembly import Assembly
    from rtctrl.loop.clock import SimulatedClock
    from rtctrl.loop.sinks import ArraySink

    class StopRefused(SimDriveSet):
        refuse = False

        def _quick_stop(self):
            if self.refuse:
                raise OSError("bus gone")
            super()._quick_stop()

        def _read(self):
            fb = super()._read()
            if self.plant.k == 40:                            # a drive fault: the supervisor trips
                self.refuse = True
                fb.fault[1] = True
            return fb

    cfg = _cfg()
    drives = StopRefused(lambda: build_plant(cfg), cfg.robot.u_max)
    drives.configure()
    drives.activate()
    drives.refuse = True
    with pytest.raises(OSError, match="bus gone"):
        drives.quick_stop()
    assert drives.state == DriveState.FAULT
    assert any(code == "fault" and "quick stop failed (OSError: bus gone)" in text for _t, code, text in drives.events)
    with pytest.raises(DriveStateError):
        drives.write(np.zeros(4))
    drives.refuse = False
    drives.fault_reset()
    drives.activate()
    assert drives.state == DriveState.ACTIVE
    drives.shutdown()

    parts = Assembly(dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, duration=0.2)))
    drives = StopRefused.open(cfg.drives, DriveWiring(period=parts.period, torque_limit=cfg.robot.u_max,
                                                      plant_factory=parts.plant))
    res = parts.run(clock=SimulatedClock(), drives=drives, controller=parts.controller(), sinks=[ArraySink(200)])
    drives.shutdown()
    assert res.reason == "safety" and res.final["state"] == "FAULT"
    assert "quick stop" not in res.safety_text and res.summary()["safety_name"] == "drive_fault"
    assert any(kind == "drive" and "quick stop failed" in text for _t, kind, text, _d in res.events)
    assert [d["quick_stop_error"] for _t, kind, _x, d in res.events if kind == "safety"] == ["OSError: bus gone"]


def test_registry_and_config_errors():
    assert backend_class("canopen402").__name__ == "CiA402DriveSet"
    with pytest.raises(ConfigError) as exc:
        backend_class("ethercat")
    assert exc.value.key == "drives.backend"
    for override, key in (("drives.backend=ethercat", "drives.backend"),
                          ("drives.node_ids=[1, 2, 3]", "drives.node_ids"),
                          ("drives.node_ids=[1, 2, 3, 3]", "drives.node_ids"),
                          ("drives.node_ids=[1, 2, 3, 128]", "drives.node_ids[3]"),
                          ("drives.heartbeat_consumer=0.05", "drives.heartbeat_consumer"),
                          ("drives.emulate=inline", "drives.emulate"),
                          ("drives.bitrate=2000000", "drives.bitrate")):
        with pytest.raises(ConfigError) as exc:
            config.load(None, [override])
        assert exc.value.key == key, override


def test_drive_side_timeout_settings_and_their_cross_checks():
    from drivers.settings import DrivesConfig, check_timeouts

    for override, key in (("drives.command_timeout=0", "drives.command_timeout"),
                          ("drives.command_timeout=0.0004", "drives.command_timeout"),   # < 1 ms: 0x1400 sub 5
                          ("drives.command_timeout=70", "drives.command_timeout"),       # > u16 ms
                          ("drives.liveness_cycles=0", "drives.liveness_cycles"),
                          ("drives.liveness_cycles=256", "drives.liveness_cycles")):
        with pytest.raises(ConfigError) as exc:
            config.load(None, [override])
        assert exc.value.key == key, override
    d = DrivesConfig(backend="canopen402")
    assert (d.command_timeout, d.liveness_cycles) == (0.2, 3)
    loop = config.default().loop
    check_timeouts(d, loop.period, loop.max_command_age)   # the defaults agree
    with pytest.raises(ConfigError) as exc:
        check_timeouts(d, 0.1, 0.01)                        # 0.2 s is 2 periods: one late cycle would stop
    assert exc.value.key == "drives.command_timeout" and "2 x loop.period" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        check_timeouts(d, 0.002, 0.2)                       # the loop's own rule must act first
    assert exc.value.key == "drives.command_timeout" and "loop.max_command_age" in str(exc.value)
    check_timeouts(dataclasses.replace(d, command_timeout=0.1004), 0.002, 0.0999)   # sent as 100 ms
    with pytest.raises(ConfigError):
        check_timeouts(dataclasses.replace(d, command_timeout=0.1004), 0.002, 0.1002)
    check_timeouts(dataclasses.replace(d, backend="sim"), 0.05, 1.0)                # no CAN drives: no rule


# ----------------------------------------------------------------------------- 402 state machine
def test_402_enable_path_and_commands_agree_between_master_and_device():
    """Following the master's command from each state reaches OPERATION ENABLED on the device side."""
    for start in (S402.SWITCH_ON_DISABLED, S402.READY_TO_SWITCH_ON, S402.SWITCHED_ON, S402.QUICK_STOP_ACTIVE):
        state, prev, path = start, 0, []
        for _ in range(5):
            if state == S402.OPERATION_ENABLED:
                break
            cw = command_towards(state, S402.OPERATION_ENABLED)
            state, prev = device_transition(state, cw, prev), cw
            path.append(state)
        assert state == S402.OPERATION_ENABLED, (start, path)
        assert state_of(STATUSWORD[state]) == state
    # Every emulated statusword decodes to its own state (CiA 402 masks).
    assert all(state_of(STATUSWORD[s]) == s for s in S402)
    oe = S402.OPERATION_ENABLED
    assert device_transition(oe, CW_QUICK_STOP, CW_ENABLE_OPERATION) == S402.QUICK_STOP_ACTIVE      # 11
    assert device_transition(oe, CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION) == S402.SWITCH_ON_DISABLED  # 9
    assert device_transition(oe, CW_SHUTDOWN, CW_ENABLE_OPERATION) == S402.READY_TO_SWITCH_ON         # 8
    assert device_transition(oe, CW_SWITCH_ON, CW_ENABLE_OPERATION) == S402.SWITCHED_ON               # 5
    assert device_transition(S402.FAULT, CW_FAULT_RESET, 0) == S402.SWITCH_ON_DISABLED               # 15
    assert device_transition(S402.FAULT, CW_FAULT_RESET, CW_FAULT_RESET) == S402.FAULT               # no edge
    assert device_transition(S402.FAULT, CW_ENABLE_OPERATION, 0) == S402.FAULT
    assert command_towards(S402.FAULT, oe) is None


# ----------------------------------------------------------------------------- bus budget
def _crc15(bits):
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return [(crc >> (14 - i)) & 1 for i in range(15)]


def _wire_bits(can_id, data):
    """Bits on the wire of a classic base-format data frame, built bit by bit and stuffed."""
    head = [0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]      # SOF, ID, RTR, IDE, r0
    head += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        head += [(byte >> (7 - i)) & 1 for i in range(8)]
    head += _crc15(head)
    stuffed, run, last = [], 0, None
    for b in head:
        stuffed.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            stuffed.append(1 - b)
            last, run = 1 - b, 1
    return len(stuffed) + 1 + 2 + 7 + 3                # CRC delimiter, ACK, EOF, intermission


def test_frame_bits_bound_real_frames():
    rng = np.random.default_rng(5)
    for n in range(9):
        for trial in range(400):
            fill = (0x00, 0xFF, 0x0F)[trial % 3]            # runs that stuff, and random payloads
            data = bytes(rng.integers(0, 256, n).tolist()) if trial % 2 else bytes([fill] * n)
            bits = _wire_bits(int(rng.integers(0, 0x800)), data)
            assert frame_bits(n, False) <= bits <= frame_bits(n), (n, data)
    assert frame_bits(0) == 55 and frame_bits(8) == 135
    # An all-zero frame with id 0 stuffs heavily: within the bound and above the unstuffed length.
    assert frame_bits(8, False) < _wire_bits(0, bytes(8)) <= frame_bits(8)


def test_cycle_budget_counts_the_documented_frames():
    from drivers.canopen402 import objects as ob

    # the documented mapping: RPDO1 = controlword, target torque, master cycle counter; TPDO1 = 8 bytes
    rpdo, tpdo = ob.pdo_struct(ob.RPDO1_MAPPING).size, ob.pdo_struct(ob.TPDO1_MAPPING).size
    assert (rpdo, tpdo) == (2 + 2 + 1, 2 + 4 + 2)
    b = cycle_budget(0.002, 1_000_000, 4, rpdo, tpdo, 0.1)
    assert b.frames == pytest.approx(1 + 4 + 4 + 4 * 0.002 / 0.1)
    assert b.bits == pytest.approx(frame_bits(0) + 4 * frame_bits(rpdo) + 4 * frame_bits(tpdo)
                                   + 0.08 * frame_bits(1))
    assert b.load == pytest.approx(b.bits / 1e6 / 0.002)
    # At 1 Mbit/s the 9 frames need ~1 ms: a 1 ms period cannot carry them.
    assert cycle_budget(0.001, 1_000_000, 4, rpdo, tpdo, 0.1).load > 0.95
    # The whole-config check: only for canopen402, naming both keys.
    assert check_config(config.default().drives, 0.001) is None
    assert check_config(config.load(None, ["drives.backend=canopen402"]).drives, 0.002).bits == pytest.approx(b.bits)
    # Built without the loader (which refuses it at load time: tests/test_config.py).
    fast = dataclasses.replace(config.default(), loop=dataclasses.replace(config.default().loop, period=0.001),
                               drives=dataclasses.replace(config.default().drives, backend="canopen402"))
    with pytest.raises(BusConfigError) as exc:
        check_config(fast.drives, fast.loop.period)
    assert "loop.period=0.001" in str(exc.value) and "drives.bitrate=1000000" in str(exc.value)


def test_shipped_hil_and_socketcan_configs_differ_from_default_only_where_documented():
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    base = config.load(repo / "config" / "default.yaml")
    hil = config.load(repo / "config" / "hil-virtual.yaml")
    sock = config.load(repo / "config" / "socketcan.yaml")
    assert dataclasses.replace(hil, drives=base.drives) == base
    # Real drives keep the deadline phase: late cycles are skipped, not caught up.
    assert dataclasses.replace(sock, drives=base.drives, loop=base.loop) == base
    assert dataclasses.replace(sock.loop, overrun=base.loop.overrun) == base.loop and sock.loop.overrun == "skip"
    for cfg in (hil, sock):
        assert cfg.drives.backend == "canopen402"
    assert (hil.drives.interface, hil.drives.emulate) == ("virtual", "inline")
    assert (sock.drives.interface, sock.drives.channel, sock.drives.emulate) == ("socketcan", "can0", "none")
    assert dataclasses.replace(hil.drives, backend="sim", channel=base.drives.channel, emulate="none") == base.drives
