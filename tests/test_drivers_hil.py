"""In-process hardware-in-the-loop: our CiA 402 master + four emulated drives on one virtual bus.

The same computed-torque controller runs a short S trajectory twice on the
same nonlinear plant: through the ``sim`` backend (plant stepped in write(),
true drive velocities) and through the ``canopen402`` backend with
``drives.emulate = inline`` (every torque and angle crosses the bus as a
PDO: int16 permille torque, int32 encoder counts, velocity by backward
difference in the master). The tool paths must agree closely, and both must
track the reference.
"""
from __future__ import annotations

import dataclasses
import uuid
from pathlib import Path

import numpy as np

from drivers.base import DriveState
from rtctrl import config
from rtctrl.assembly import build_plant, open_drives
from rtctrl.control.computed_torque import ComputedTorqueController
from rtctrl.model import Robot
from rtctrl.model.trajectory import Reference

REPO = Path(__file__).resolve().parents[1]
STEPS = 500                     # 1 s at 2 ms: the start of the S


def _config(**drives):
    cfg = config.load(REPO / "config" / "hil-virtual.yaml")
    traj = dataclasses.replace(cfg.trajectory, t_start=0.05, duration=2.0, t_end=2.1)
    return dataclasses.replace(cfg, trajectory=traj,
                               disturbance=dataclasses.replace(cfg.disturbance, enabled=False),
                               drives=dataclasses.replace(cfg.drives, channel=f"hil-{uuid.uuid4().hex}", **drives))


def _run(cfg, ctl=None):
    """Closed loop read -> ``ctl`` (default: computed torque) -> write; returns true tool positions,
    references, torques."""
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    plants = []

    def factory():
        plants.append(build_plant(cfg))
        return plants[-1]

    drives = open_drives(cfg, factory)
    try:
        drives.configure()
        drives.activate()
        plant = plants[0]
        ctl = ctl or ComputedTorqueController(robot, ref, cfg.loop.period)
        fb = drives.read()
        ctl.reset(fb.angle, 0.0)
        P, PD, U = np.empty((STEPS, 2)), np.empty((STEPS, 2)), np.empty((STEPS, 4))
        for k in range(STEPS):
            if k:
                fb = drives.read()
            assert not fb.fault.any() and not fb.stale.any()
            P[k], PD[k] = plant.state[:2], ref.sample(k * cfg.loop.period)[0]
            U[k] = ctl.update(k, fb, None)
            drives.write(U[k])
        assert drives.state == DriveState.ACTIVE
        drives.deactivate()
    finally:
        drives.shutdown()
    return P, PD, U


def test_hil_over_virtual_can_tracks_like_the_sim_backend():
    cfg = _config()
    assert cfg.drives.backend == "canopen402" and cfg.drives.emulate == "inline"
    P_can, PD, U_can = _run(cfg)
    P_sim, PD_sim, U_sim = _run(dataclasses.replace(cfg, drives=dataclasses.replace(
        cfg.drives, backend="sim", emulate="none")))
    assert np.array_equal(PD, PD_sim)
    travel = np.max(np.linalg.norm(PD - PD[0], axis=1))
    e_sim = np.linalg.norm(P_sim - PD, axis=1)
    e_can = np.linalg.norm(P_can - PD, axis=1)
    gap = np.linalg.norm(P_can - P_sim, axis=1)
    assert travel > 0.01                                   # the robot really moved (> 1 cm)
    assert e_sim.max() < 1e-4 and e_can.max() < 1e-4       # both track to < 0.1 mm
    # Over the bus the loop sees quantised torques (0.25 mN m steps), q = 6 urad encoder counts and
    # a differenced velocity; the paths still agree to a small fraction of the tracking error.
    assert gap.max() < 0.1 * e_sim.max()
    # The torque gap is the kd term acting on the velocity quantisation: the second-order
    # difference is off by at most 2q/T = 6 mrad/s per drive, ~ kd * M * 1.5 mm/s * l1 ~ 10 mN m.
    du = np.abs(U_can - U_sim)
    peak = np.max(np.abs(U_sim))
    assert du.max() < 0.05 * peak and np.sqrt(np.mean(du ** 2)) < 0.02 * peak


def test_hil_thread_mode_exchanges_every_cycle():
    """Emulated drives in their own thread: read() waits (up to read_timeout) for each cycle's TPDOs."""
    cfg = _config(emulate="thread", read_timeout=0.2)
    drives = open_drives(cfg)
    try:
        drives.configure()
        drives.activate()
        for _ in range(20):
            fb = drives.read()
            assert not fb.stale.any() and not fb.fault.any()
            drives.write(np.full(4, 0.01))
        assert np.allclose(drives.read().torque, 0.01)
    finally:
        drives.shutdown()


def test_shutdown_before_configure_releases_the_emulated_drives():
    drives = open_drives(_config(emulate="thread"))
    emu = drives.owned[0]
    assert emu.serving
    drives.shutdown()
    assert not emu.serving and drives.state == DriveState.SHUTDOWN
    drives.shutdown()


def test_the_compiled_cycles_over_can_give_the_pieces_floats_bitwise():
    """Over the bus (quantised torques, encoder counts, differenced velocities) the compiled cycles see the
    same float64 feedback arrays as on the sim backend: the default MPC kind (mpc_cycle) and computed
    torque (ct_cycle) command bitwise the torques of the same controllers with the compiled cycle off."""
    from control_fixtures import classical_gains, make

    cfg = _config()
    mpc_cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, kind="mpc_ha_reference"))
    gains = classical_gains(mpc_cfg)
    robot, ref = Robot(cfg.robot), Reference(cfg.trajectory)
    for build in (lambda: make(mpc_cfg, gains),
                  lambda: ComputedTorqueController(robot, ref, cfg.loop.period)):
        fused, pieces = build(), build()
        assert fused._cycle is not None
        pieces._cycle = None
        P_fused, _, U_fused = _run(cfg, fused)
        P_pieces, _, U_pieces = _run(cfg, pieces)
        assert np.abs(U_fused).max() > 1e-3                  # the drives were really driven
        assert U_fused.tobytes() == U_pieces.tobytes() and P_fused.tobytes() == P_pieces.tobytes()  # bytes: -0.0, NaN
