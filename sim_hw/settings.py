"""The ``plant`` configuration section: the simulated robot's deviations from the model.

Light module (no numpy import). The defaults give an ideal plant (the model
itself, no friction mismatch, no saturation beyond the drive limit, ideal
encoders); the options make it realistic.
"""
from __future__ import annotations

from dataclasses import dataclass

from rtctrl.schema import setting


@dataclass(frozen=True)
class PlantConfig:
    """Nonlinear plant options (sim_hw.plant.Plant)."""

    coulomb_friction: float = setting(0.0, unit="N m",
                                      doc="extra Coulomb friction per drive unknown to the model (tanh-smoothed)",
                                      ge=0, le=10)
    mass_factor: float = setting(1.0, unit="1", doc="true masses m1, m2, m_p = factor x model", gt=0,
                                 le=100)
    inertia_factor: float = setting(1.0, unit="1", doc="true inertias i1c, i2c, j_d = factor x model",
                                    gt=0, le=100)
    friction_factor: float = setting(1.0, unit="1", doc="true viscous and model Coulomb friction = factor x model",
                                     ge=0, le=100)
    torque_limit: float | None = setting(None, unit="N m",
                                         doc="physical torque saturation per drive; null = robot.u_max", gt=0)
    encoder_counts: int = setting(0, unit="counts/rev", doc="encoder resolution at the arm; 0 = no quantisation",
                                  ge=0)
    encoder_noise: float = setting(0.0, unit="rad", doc="std of independent white encoder noise per drive "
                                   "(at most 0.1 rad: beyond it no pose can be read)", ge=0, le=0.1)
    substeps: int = setting(1, unit="", doc="RK4 sub-steps per control period (each costs a model evaluation "
                            "inside the cycle)", ge=1, le=1000)
    seed: int = setting(2, unit="", doc="random seed of the independent encoder noise", ge=0)
