"""Simulated plant: integration accuracy, determinism, saturation, mismatch, sensors, disturbance."""
import numpy as np
import pytest
import scipy.integrate

from rtctrl.errors import UnreachablePoseError
from rtctrl.model import Robot
from rtctrl.model.disturbance import DisturbanceGenerator
from rtctrl.model.settings import DisturbanceConfig
from sim_hw.plant import Plant
from sim_hw.settings import PlantConfig

TS = 0.002


def _inputs(n, seed=0):
    return 0.05 * np.random.default_rng(seed).standard_normal((n, 4))


def _rk4_error(substeps):
    robot = Robot()
    plant = Plant(robot, PlantConfig(coulomb_friction=0.02, substeps=substeps), TS)
    p0 = np.array([0.02, -0.03])
    plant.reset(p0)
    U = np.repeat(0.3 * np.random.default_rng(0).standard_normal((10, 4)), 10, axis=0)   # piecewise constant
    x = np.r_[p0, 0.0, 0.0]
    for u in U:
        plant.step(u)
        sol = scipy.integrate.solve_ivp(lambda t, z: plant.true.dynamics(z, u), (0.0, TS), x,
                                        method="DOP853", rtol=1e-13, atol=1e-16)
        x = sol.y[:, -1]
    assert np.linalg.norm(plant.state[:2] - p0) > 1e-3          # it really moved
    assert plant.k == 100 and plant.t == pytest.approx(0.2)
    return np.abs(plant.state - x).max() / np.abs(x).max()


def test_rk4_against_an_independent_integrator():
    e1, e4 = _rk4_error(1), _rk4_error(4)
    assert e1 < 1e-7
    assert e4 < e1 / 100           # fourth order: 4 sub-steps cut the error ~256x


def test_deterministic_for_a_seed():
    robot = Robot()
    cfg = PlantConfig(encoder_noise=1e-4)

    def run(seed):
        plant = Plant(robot, cfg, TS, DisturbanceGenerator(DisturbanceConfig(), TS, seed=7), seed=seed)
        plant.reset(np.zeros(2))
        out = []
        for u in _inputs(50, seed=1):
            plant.step(u)
            out.append(np.r_[plant.state, plant.encoder_angles()])
        return np.array(out)

    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a, b)
    assert np.array_equal(a[:, :4], c[:, :4]) and not np.array_equal(a[:, 4:], c[:, 4:])


def test_torque_saturation():
    robot = Robot()
    sat = Plant(robot, PlantConfig(torque_limit=0.3), TS)
    ref = Plant(robot, PlantConfig(), TS)
    sat.reset(np.zeros(2))
    ref.reset(np.zeros(2))
    u = np.array([2.0, -0.1, -5.0, 0.2])
    sat.step(u)
    ref.step(np.clip(u, -0.3, 0.3))
    assert np.array_equal(sat.applied_torque, [0.3, -0.1, -0.3, 0.2])
    assert np.array_equal(sat.state, ref.state)
    default = Plant(robot, PlantConfig(), TS)
    default.step(np.full(4, 3.0))
    assert np.array_equal(default.applied_torque, np.full(4, robot.params.u_max))


def test_mismatch_factors():
    robot = Robot()
    cfg = PlantConfig(mass_factor=1.1, inertia_factor=0.9, friction_factor=2.0, coulomb_friction=0.015)
    t = Plant(robot, cfg, TS).true.params
    m = robot.params
    assert (t.m1, t.m2, t.m_p) == pytest.approx((1.1 * m.m1, 1.1 * m.m2, 1.1 * m.m_p))
    assert (t.inertia_1c, t.inertia_2c, t.j_d) == pytest.approx((0.9 * m.inertia_1c, 0.9 * m.inertia_2c, 0.9 * m.j_d))
    assert (t.b, t.f_c) == pytest.approx((2.0 * m.b, 0.015))
    # the Coulomb friction is felt: a coasting robot loses more energy
    coast = []
    for c in (0.0, 0.015):
        plant = Plant(robot, PlantConfig(coulomb_friction=c), TS)
        plant.reset(np.zeros(2), np.array([0.05, 0.02]))
        for _ in range(100):
            plant.step(np.zeros(4))
        coast.append(robot.kinetic_energy(plant.state))
    assert coast[1] < 0.9 * coast[0]


def test_measurement_and_force_noise_conventions():
    robot = Robot()
    dcfg = DisturbanceConfig(sigma_a=0.05, sigma_y=2e-4)
    gen = DisturbanceGenerator(dcfg, TS, seed=9)
    plant = Plant(robot, PlantConfig(), TS, gen)
    quiet = Plant(robot, PlantConfig(), TS)
    p0 = np.array([0.03, 0.01])
    for pl in (plant, quiet):
        pl.reset(p0)
    for k in range(20):                           # calm part of the signal
        w = gen.sample(plant.k)
        # encoders: FK(theta_meas) = p + sigma_y w_y to first order
        y = robot.fk(plant.encoder_angles())
        assert np.abs(y - plant.state[:2] - dcfg.sigma_y * w[2:]).max() < 0.02 * dcfg.sigma_y * np.abs(w[2:]).max()
        # force: the extra velocity over one period is sigma_a w_a Ts (M frozen at the period start)
        u = _inputs(1, seed=k)[0]
        quiet.reset(plant.state[:2], plant.state[2:])
        plant.step(u)
        quiet.step(u)
        dv = plant.state[2:] - quiet.state[2:]
        assert np.allclose(dv, dcfg.sigma_a * w[:2] * TS, rtol=1e-3, atol=1e-12)


def test_encoder_quantisation_and_noise():
    robot = Robot()
    plant = Plant(robot, PlantConfig(encoder_counts=4096), TS)
    plant.reset(np.array([0.01, 0.02]))
    q = 2 * np.pi / 4096
    th = plant.encoder_angles()
    assert np.allclose(th / q, np.round(th / q), atol=1e-9)
    assert np.abs(th - robot.ik(np.array([0.01, 0.02]))).max() <= q / 2 + 1e-15
    noisy = Plant(robot, PlantConfig(encoder_noise=1e-3), TS)
    noisy.reset(np.zeros(2))
    assert np.array_equal(noisy.encoder_angles(), noisy.encoder_angles())     # same step, same reading
    errs = []
    for _ in range(2000):
        errs.append(noisy.encoder_angles() - robot.ik(noisy.state[:2]))
        noisy.step(np.zeros(4))                  # stays at rest
    assert np.std(errs) == pytest.approx(1e-3, rel=0.05)
    assert np.allclose(noisy.drive_velocities(), 0.0)


def test_drive_velocities_and_reset_errors():
    robot = Robot()
    plant = Plant(robot, PlantConfig(), TS)
    plant.reset(np.zeros(2))
    for u in _inputs(20, seed=2):
        plant.step(u)
    x = plant.state
    h = 1e-3                                   # s; displacement h*v ~ 1e-5 m
    fd = (robot.ik(x[:2] + h * x[2:]) - robot.ik(x[:2] - h * x[2:])) / (2 * h)
    assert np.allclose(plant.drive_velocities(), fd, rtol=1e-6, atol=1e-12)
    with pytest.raises(UnreachablePoseError, match="leg 3"):
        plant.reset(np.array([0.2, 0.15]))


def _disturbance_seen(plant: Plant, steps: int) -> np.ndarray:
    """Per step the disturbance and noise the plant applies: sigma_a w_a, sigma_y w_y, the encoder noise."""
    out = []
    for _ in range(steps):
        out.append(np.r_[plant._w_a, plant._w_y, plant._enc_noise])
        plant.step(np.zeros(4))
    return np.array(out)


def test_the_disturbance_restarts_at_the_first_enable_whatever_ran_before():
    """The sim drives restart the plant's disturbance and noise when first enabled: after 317 feedback-only
    cycles (a start-up gate; not a multiple of the 128-step window) the run sees bitwise the draw, on the
    same time axis (the gain window included), of a run enabled at once; later enables change nothing."""
    import drivers
    from drivers.base import DriveState, DriveWiring
    from drivers.settings import DrivesConfig

    dcfg = DisturbanceConfig(window_start=0.5, window_end=0.7)        # the gain window inside the 500 steps
    seen = []
    for gate in (0, 317):
        plant = Plant(Robot(), PlantConfig(encoder_noise=1e-4), TS, DisturbanceGenerator(dcfg, TS, seed=7), seed=3)
        plant.reset(np.zeros(2))
        drives = drivers.open_drives(DrivesConfig(), DriveWiring(period=TS, torque_limit=0.5,
                                                                 plant_factory=lambda p=plant: p))
        drives.configure()
        for _ in range(gate):
            drives.read()
        drives.activate()
        assert drives.state == DriveState.ACTIVE
        seen.append(_disturbance_seen(drives.plant, 500))
        drives.deactivate()
        drives.activate()                                              # a second enable: no restart
        origin = max(gate - 1, 0)                                      # the first read steps nothing
        assert drives.plant._k0 == origin and drives.plant.k == origin + 500
        drives.shutdown()
    assert seen[0].tobytes() == seen[1].tobytes()
    in_window = slice(int(0.5 / TS), int(0.7 / TS))
    assert np.abs(seen[0][in_window, :2]).mean() > 3 * np.abs(seen[0][:int(0.5 / TS), :2]).mean()   # the gain


def test_restarting_the_disturbance_at_step_0_changes_nothing():
    """Offline runs enable at step 0: there the restart (reseed, redraw the window) gives the same draw as
    the reset did (their results stay bitwise); one 7 steps later starts the draw again from there."""
    def seen(restart: bool) -> np.ndarray:
        plant = Plant(Robot(), PlantConfig(encoder_noise=1e-4), TS,
                      DisturbanceGenerator(DisturbanceConfig(), TS, seed=7), seed=3)
        plant.reset(np.zeros(2))
        if restart:
            plant.restart_disturbance()
        return _disturbance_seen(plant, 300)

    assert seen(True).tobytes() == seen(False).tobytes()
    plant = Plant(Robot(), PlantConfig(encoder_noise=1e-4), TS, DisturbanceGenerator(DisturbanceConfig(), TS, seed=7),
                  seed=3)
    plant.reset(np.zeros(2))
    for _ in range(7):
        plant.step(np.zeros(4))
    plant.restart_disturbance()
    assert _disturbance_seen(plant, 300).tobytes() == seen(False).tobytes()
