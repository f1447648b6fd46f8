"""A year of 15-minute load profiles from the BDEW standard load profiles (demandlib).

Each load gets a standard profile (household H0 for most, a commercial G0-G6 profile for
the larger three-phase loads and a seeded share of the others), multiplied by its own
autocorrelated log-normal process (correlation time of hours, standard deviation 25% by
default) so that loads are correlated through the shared shape but not identical, then
scaled so that its peak equals its nominal kW. Reactive power follows with a power factor
that drifts slowly around the load's nominal one.
"""

from __future__ import annotations

import functools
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
        kinds = ["feeder loadshape" if k.startswith("loadshape:") else k for k in self.kinds]
        return {
            "source": "demandlib BDEW standard load profiles (get_scaled_power_profiles)",
            "step_minutes": STEP_MINUTES,
            "start": self.start,
            "steps": int(self.p_kw.shape[0]),
            "variation": "per-load autocorrelated log-normal multiplier (AR(1) in log space)",
            "peak_scaling": "each load's peak equals its nominal kW",
            "kinds": dict(sorted({k: kinds.count(k) for k in set(kinds)}.items())),
            **{f"config_{k}": v for k, v in asdict(self.config).items()},
        }


@functools.lru_cache(maxsize=4)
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
    # stationary AR(1): x0 ~ N(0, 1), x_t = phi x_{t-1} + sqrt(1 - phi^2) eps_t, in place
    # (a year of every load of EPRI ckt24 is 136 million numbers: no temporaries)
    x = rng.standard_normal((n, steps))
    zi = (phi * x[:, :1]) if steps else np.zeros((n, 1))
    x[:, 1:] = lfilter([np.sqrt(1.0 - phi**2)], [1.0, -phi], x[:, 1:], axis=-1, zi=zi)[0]
    x *= s
    x -= 0.5 * s**2
    return np.exp(x, out=x).T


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


def step_times(start: str, steps: int = STEPS_PER_YEAR, timezone: str = "Etc/GMT-1") -> Any:
    """Middle of each 15-minute step as a timezone-aware pandas index."""
    import pandas as pd

    t0 = pd.Timestamp(start).tz_localize(None).tz_localize(timezone)
    return pd.date_range(t0 + pd.Timedelta(minutes=STEP_MINUTES / 2), periods=steps,
                         freq=f"{STEP_MINUTES}min")


def source_profile(steps: int, min_pu: float, max_pu: float, seed: int,
                   daily_share: float = 0.5, drift_tau_hours: float = 48.0) -> np.ndarray:
    """The substation (transmission-side) voltage of every step, within ``[min, max]`` p.u.

    A daily shape (high at night when the transmission grid is lightly loaded, lowest at
    the evening peak) plus a slow AR(1) drift, mapped smoothly into the band with tanh so
    that the band is never left and its edges are approached but not clipped.
    """
    half = 0.5 * (max_pu - min_pu)
    centre = 0.5 * (max_pu + min_pu)
    if half == 0:
        return np.full(steps, centre)
    hours = (np.arange(steps) + 0.5) * STEP_MINUTES / 60.0
    day = (np.cos(2 * np.pi * (hours % 24 - 3.0) / 24.0)
           + 0.35 * np.cos(4 * np.pi * (hours % 24 - 3.0) / 24.0)) / 1.35
    rng = np.random.default_rng([int(seed), 1])
    drift = np.log(_ar1_lognormal(rng, steps, 1, 1.0, drift_tau_hours)[:, 0])
    drift = (drift - drift.mean()) / (drift.std() or 1.0) if steps > 1 else drift * 0
    x = daily_share * day + (1.0 - daily_share) * 0.8 * drift
    return centre + half * np.tanh(1.2 * x)


def cloud_index(steps: int, seed: int) -> np.ndarray:
    """A seeded clear-sky index per step (0..1): a weather type per day, gusty when partly.

    Each day is clear (index ~0.97), partly cloudy (mean 0.65 with fast fluctuation,
    correlation time 1 h) or overcast (~0.3), as a Markov chain that keeps the weather of
    the day before with probability 0.6.
    """
    rng = np.random.default_rng([int(seed), 2])
    per_day = 24 * 60 // STEP_MINUTES
    days = -(-steps // per_day)
    types = np.empty(days, dtype=int)
    probs = np.array([0.4, 0.4, 0.2])
    types[0] = rng.choice(3, p=probs)
    for d in range(1, days):
        types[d] = types[d - 1] if rng.random() < 0.6 else rng.choice(3, p=probs)
    mean = np.array([0.97, 0.65, 0.3])[types]
    spread = np.array([0.03, 0.35, 0.15])[types]
    fast = np.log(_ar1_lognormal(rng, days * per_day, 1, 1.0, 1.0)[:, 0])
    fast = fast / (fast.std() or 1.0)
    k = np.repeat(mean, per_day) + np.repeat(spread, per_day) * 0.5 * np.tanh(fast)
    return np.clip(k, 0.02, 1.0)[:steps]


def irradiance_pu(times: Any, latitude_deg: float, longitude_deg: float, altitude_m: float,
                  tilt_deg: float = 30.0, azimuth_deg: float = 180.0) -> np.ndarray:
    """Clear-sky plane-of-array irradiance (pvlib, Ineichen) per step, in kW/m²."""
    from pvlib import irradiance, location

    site = location.Location(latitude_deg, longitude_deg, tz=str(times.tz), altitude=altitude_m)
    cs = site.get_clearsky(times, model="ineichen")
    sun = site.get_solarposition(times)
    poa = irradiance.get_total_irradiance(tilt_deg, azimuth_deg, sun["apparent_zenith"],
                                          sun["azimuth"], cs["dni"], cs["ghi"], cs["dhi"])
    g = np.nan_to_num(poa["poa_global"].to_numpy(dtype=float), nan=0.0)
    g[sun["apparent_zenith"].to_numpy() >= 90.0] = 0.0
    return np.clip(g, 0.0, None) / 1000.0


@functools.lru_cache(maxsize=8)
def clear_sky_year(start: str, steps: int, timezone: str, latitude_deg: float,
                   longitude_deg: float, altitude_m: float, tilt_deg: float,
                   azimuth_deg: float) -> np.ndarray:
    """:func:`irradiance_pu` of every step from ``start`` (cached; read-only)."""
    g = irradiance_pu(step_times(start, steps, timezone), latitude_deg, longitude_deg,
                      altitude_m, tilt_deg, azimuth_deg)
    g.flags.writeable = False
    return g


@dataclass
class LoadShape:
    """An OpenDSS loadshape as read from the compiled feeder.

    Attributes:
        name: the loadshape's name.
        interval_h: hours between points (0 = irregular, ``hours`` given).
        p_mult: active power multipliers (or kW when ``use_actual``).
        q_mult: reactive multipliers (or kvar); empty when the shape has none.
        use_actual: the values are powers, not multipliers.
        hours: time of each point (irregular shapes only).
    """

    name: str
    interval_h: float
    p_mult: np.ndarray
    q_mult: np.ndarray
    use_actual: bool = False
    hours: np.ndarray | None = None


def resample_shape(values: np.ndarray, interval_h: float, steps: int,
                   hours: np.ndarray | None = None) -> np.ndarray:
    """A loadshape's values averaged over each 15-minute step, repeated over the year.

    Point ``j`` holds for ``[j, j + 1) * interval``; a shape shorter than the year repeats
    (as OpenDSS repeats a yearly shape). Irregular shapes (``hours``) hold each value from
    its hour to the next.
    """
    step_h = STEP_MINUTES / 60.0
    v = np.asarray(values, dtype=float)
    if hours is not None and len(hours) == len(v) and (interval_h <= 0):
        period = float(hours[-1]) if hours[-1] > 0 else 24.0
        grid = (np.arange(steps) * step_h) % period
        idx = np.clip(np.searchsorted(hours, grid, side="right") - 1, 0, len(v) - 1)
        return v[idx]
    period_h = interval_h * len(v)
    if interval_h >= step_h:
        idx = (np.floor(np.arange(steps) * step_h / interval_h).astype(int)) % len(v)
        return v[idx]
    per_step = step_h / interval_h
    m = round(per_step)
    if abs(per_step - m) < 1e-9 and len(v) % m == 0:
        blocks = v.reshape(-1, m).mean(axis=1)
        return np.resize(blocks, steps)
    # fine and irregular: integrate the step function over each 15-minute window
    edges = np.arange(len(v) + 1) * interval_h
    cum = np.concatenate([[0.0], np.cumsum(v * interval_h)])
    t = np.arange(steps + 1) * step_h
    turns, rem = np.divmod(t, period_h)
    area = turns * cum[-1] + np.interp(rem, edges, cum)
    return np.diff(area) / step_h


def apply_load_shapes(profiles: Profiles, feeder: Feeder, shapes: list[LoadShape | None]
                      ) -> tuple[Profiles, int]:
    """Replace the BDEW profile of every load that has its own loadshape.

    A load with a shape draws ``kW x mult x variation`` (``mult`` resampled to 15 minutes,
    ``variation`` the same per-load log-normal process as the BDEW loads), reactive power
    ``kvar x qmult`` or, without a ``qmult``, ``kvar x mult`` (OpenDSS's own rule).

    Returns:
        The new profiles and how many loads follow their own shape.
    """
    steps = profiles.p_kw.shape[0]
    p = profiles.p_kw.copy()
    q = profiles.q_kvar.copy()
    kinds = list(profiles.kinds)
    rng = np.random.default_rng([int(profiles.config.seed), 3])
    n = len(feeder.loads)
    mult = _ar1_lognormal(rng, steps, n, profiles.config.sigma, profiles.config.tau_hours)
    cache: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    used = 0
    for k, (ld, sh) in enumerate(zip(feeder.loads, shapes, strict=True)):
        if sh is None or len(sh.p_mult) == 0:
            continue
        if sh.name not in cache:
            pm = resample_shape(sh.p_mult, sh.interval_h, steps, sh.hours)
            qm = (resample_shape(sh.q_mult, sh.interval_h, steps, sh.hours)
                  if len(sh.q_mult) == len(sh.p_mult) else None)
            cache[sh.name] = (pm, qm)
        pm, qm = cache[sh.name]
        scale_p = 1.0 if sh.use_actual else ld.kw
        scale_q = 1.0 if sh.use_actual else ld.kvar
        p[:, k] = scale_p * pm * mult[:, k]
        if qm is not None:
            q[:, k] = scale_q * qm * mult[:, k]
        else:
            q[:, k] = p[:, k] * (ld.kvar / ld.kw if ld.kw else 0.0)
        kinds[k] = f"loadshape:{sh.name}"
        used += 1
    return Profiles(p_kw=p, q_kvar=q, kinds=kinds, config=profiles.config,
                    start=profiles.start), used
