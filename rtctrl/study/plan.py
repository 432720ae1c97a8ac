"""The study's runs: every (kind, disturbance, seed) with its undisturbed twin, and their cache keys.

A disturbance spec of ``--disturbances`` sets ``disturbance.model`` on top of the
configured ``disturbance`` section (its other keys, e.g. sigma_w or ss_A..ss_D, stay):

    white | ar | statespace | worst_case | worst_case:KIND     that model
    ar:ALPHA                                                  ar, alpha = ALPHA on all four channels
    ar:ALPHA_A/ALPHA_Y                                        ar, alpha_a = (ALPHA_A,)*2, alpha_y = (ALPHA_Y,)*2

Seeds: ``disturbance.seed`` + 0, 1, ..., N - 1 (the same seeds for every kind and
disturbance: the runs are paired). The twin of a run is the same configuration with
``disturbance.enabled = false`` and its seed set to 0 (the seed has no effect then), so one
twin serves every seed. A run's cache key hashes its whole configuration
(:meth:`rtctrl.config.Config.digest`) and :data:`FORMAT`.
"""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

from rtctrl.compare.runner import with_kind
from rtctrl.errors import ConfigError

if TYPE_CHECKING:
    from rtctrl.config import Config
    from rtctrl.model.settings import DisturbanceConfig

#: Bump when what a cached run contains or how it is computed changes.
FORMAT = 1


@dataclass(frozen=True)
class RunSpec:
    """One disturbed run of the study and its undisturbed twin (``cfg``, ``twin``: whole configurations);
    ``point`` = (q_u, q_du) of a weight grid point (:mod:`rtctrl.study.grid`; q_du NaN where the kind
    has none), None for a run at the configured weights."""

    kind: str
    disturbance: str
    seed: int
    cfg: Config
    twin: Config
    point: tuple[float, float] | None = None

    @property
    def label(self) -> str:
        """``kind/disturbance/seed``, with ``@q_u=..,q_du=..`` for a grid point."""
        at = "" if self.point is None else f"@q_u={self.point[0]:g},q_du={self.point[1]:g}"
        return f"{self.kind}{at}/{self.disturbance}/{self.seed}"


def _number(text: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ConfigError("--disturbances", f"{spec!r}: {text!r} is not a number") from None
    if not -1.0 < value < 1.0:
        raise ConfigError("--disturbances", f"{spec!r}: an AR coefficient must lie in (-1, 1), got {value:g}")
    return value


def parse_disturbance(spec: str, base: DisturbanceConfig) -> DisturbanceConfig:
    """The ``disturbance`` section of one ``--disturbances`` item on top of ``base`` (see the module
    docstring); validated (:class:`ConfigError` naming ``--disturbances`` or the key)."""
    model, sep, arg = spec.partition(":")
    if model == "ar" and sep:
        a, slash, ay = arg.partition("/")
        alpha_a = (_number(a, spec),) * 2
        alpha_y = (_number(ay, spec),) * 2 if slash else alpha_a
        d = dataclasses.replace(base, model="ar", alpha_a=alpha_a, alpha_y=alpha_y)
    else:
        d = dataclasses.replace(base, model=spec)
    try:
        d.validate()
    except ConfigError as exc:
        raise ConfigError("--disturbances", f"{spec!r}: {exc.under('disturbance')}") from None
    return d


def twin_of(cfg: Config) -> Config:
    """``cfg`` without the disturbance (``enabled = false``, seed 0): the undisturbed twin."""
    return dataclasses.replace(cfg, disturbance=dataclasses.replace(cfg.disturbance, enabled=False, seed=0))


def make_plan(cfg: Config, kinds: Sequence[str], disturbances: Sequence[str], seeds: int,
              offset: int = 0) -> list[RunSpec]:
    """Every (kind, disturbance, seed) of the study on ``cfg`` (taken as given, e.g. with the
    comparison's mismatch), in that nesting order; seeds ``disturbance.seed + offset + 0 .. seeds - 1``."""
    if seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {seeds}")
    sections = {d: parse_disturbance(d, cfg.disturbance) for d in disturbances}
    out = []
    for kind in kinds:
        for name, section in sections.items():
            for i in range(seeds):
                seed = cfg.disturbance.seed + offset + i
                c = with_kind(dataclasses.replace(cfg, disturbance=dataclasses.replace(section, seed=seed)), kind)
                out.append(RunSpec(kind, name, seed, c, twin_of(c)))
    return out


def run_key(cfg: Config) -> str:
    """Cache key of one run: SHA-256 of :data:`FORMAT` and the whole configuration's digest."""
    return hashlib.sha256(f"rtctrl-study-{FORMAT}:{cfg.digest()}".encode()).hexdigest()
