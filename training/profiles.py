"""A year of 15-minute load profiles from the BDEW standard load profiles (demandlib).

Each load gets a standard profile (household H0 for most, a commercial G0-G6 profile for
the larger three-phase loads and a seeded share of the others), multiplied by its own
autocorrelated log-normal process (correlation time of hours, standard deviation 25% by
default) so that loads are correlated through the shared shape but not identical, then
scaled so that its peak equals its nominal kW. Reactive power follows with a power factor
that drifts slowly around the load's nominal one.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from grid.feeder import Feeder

STEPS_PER_YEAR = 35_040
STEP_MINUTES = 15
COMMERCIAL = ("g0", "g1", "g2", "g3", "g4", "g5", "g6")


@dataclass(frozen=True)
class ProfileConfig:
    """How the profiles are made.

    Attributes:
        year: calendar year of the BDEW profiles (holidays and weekdays follow it).
        seed: seed of every random choice.
        sigma: standard deviation of each load's multiplicative variation (0.25 = 25%).
        tau_hours: correlation time of that variation.
        pf_sigma: relative standard deviation of each load's tan(phi).
        pf_tau_hours: correlation time of the power-factor drift.
        commercial_share: share of single-phase loads given a commercial profile;
            three-phase loads always get one.
    """

    year: int = 2023
    seed: int = 0
    sigma: float = 0.25
    tau_hours: float = 3.0
    pf_sigma: float = 0.10
    pf_tau_hours: float = 12.0
    commercial_share: float = 0.15


@dataclass
class Profiles:
    """A year of load powers.

    Attributes:
        p_kw: (steps, loads) active power set points, kW.
        q_kvar: (steps, loads) reactive power set points, kvar.
        kinds: the BDEW profile of each load.
        config: how they were made.
        start: ISO timestamp of the first step.
    """

    p_kw: np.ndarray
    q_kvar: np.ndarray
    kinds: list[str]
    config: ProfileConfig
    start: str

    def metadata(self) -> dict[str, Any]:
        """A description of the profiles for the dataset's metadata."""
        return {
            "source": "demandlib BDEW standard load profiles (get_scaled_power_profiles)",
            "step_minutes": STEP_MINUTES,
            "start": self.start,
            "steps": int(self.p_kw.shape[0]),
            "variation": "per-load autocorrelated log-normal multiplier (AR(1) in log space)",
            "peak_scaling": "each load's peak equals its nominal kW",
            "kinds": dict(sorted({k: self.kinds.count(k) for k in set(self.kinds)}.items())),
            **{f"config_{k}": v for k, v in asdict(self.config).items()},
        }


def _bdew_shapes(year: int) -> tuple[dict[str, np.ndarray], str]:
    import pandas as pd  # noqa: F401  (demandlib needs pandas < 3)
    from demandlib import bdew

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slp = bdew.ElecSlp(year)
        df = slp.get_scaled_power_profiles(dict.fromkeys(("h0", *COMMERCIAL), 1.0))
    shapes = {c: df[c].to_numpy(dtype=float)[:STEPS_PER_YEAR] for c in df.columns}
    return shapes, df.index[0].isoformat()


def _ar1_lognormal(rng: np.random.Generator, steps: int, n: int, sigma: float,
                   tau_hours: float) -> np.ndarray:
    """Multipliers with mean 1, standard deviation ``sigma`` and correlation time ``tau``."""
    if sigma <= 0:
        return np.ones((steps, n))
    from scipy.signal import lfilter

    phi = float(np.exp(-(STEP_MINUTES / 60.0) / tau_hours))
    s = np.sqrt(np.log1p(sigma**2))
    eps = rng.standard_normal((n, steps))
    # stationary AR(1): x0 ~ N(0, 1), x_t = phi x_{t-1} + sqrt(1 - phi^2) eps_t
    zi = (phi * eps[:, :1]) if steps else np.zeros((n, 1))
    x = np.empty_like(eps)
    x[:, 0] = eps[:, 0]
    x[:, 1:] = lfilter([np.sqrt(1.0 - phi**2)], [1.0, -phi], eps[:, 1:], axis=-1, zi=zi)[0]
    x = x.T
    return np.exp(s * x - 0.5 * s**2)


def make_profiles(feeder: Feeder, config: ProfileConfig | None = None) -> Profiles:
    """A year of P and Q set points for every load of the feeder, reproducible from the seed."""
    cfg = config or ProfileConfig()
    rng = np.random.default_rng(cfg.seed)
    shapes, start = _bdew_shapes(cfg.year)
    n = len(feeder.loads)
    kinds: list[str] = []
    for ld in feeder.loads:
        three_phase = len(ld.nodes) >= 3
        if three_phase or rng.random() < cfg.commercial_share:
            kinds.append(COMMERCIAL[int(rng.integers(len(COMMERCIAL)))])
        else:
            kinds.append("h0")
    base = np.stack([shapes[k] / shapes[k].max() for k in kinds], axis=1)
    steps = base.shape[0]
    mult = _ar1_lognormal(rng, steps, n, cfg.sigma, cfg.tau_hours)
    p = base * mult
    p = p / p.max(axis=0, keepdims=True)
    kw = np.array([ld.kw for ld in feeder.loads])
    kvar = np.array([ld.kvar for ld in feeder.loads])
    p_kw = p * kw
    tan_nom = np.divide(kvar, kw, out=np.zeros(n), where=kw != 0)
    tan = tan_nom * _ar1_lognormal(rng, steps, n, cfg.pf_sigma, cfg.pf_tau_hours)
    q_kvar = p_kw * tan
    return Profiles(p_kw=p_kw, q_kvar=q_kvar, kinds=kinds, config=cfg, start=start)
