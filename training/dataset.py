"""Training data for the neural estimators: noisy measurements drawn from the simulated truth.

A :class:`Dataset` ties the truth of a feeder (``DIR/truth``) to a scenario's measurement
plan and the shared input encoding (:class:`grid.features.InputLayout`). Inputs are drawn
on demand: every call of :meth:`Dataset.inputs` samples the plan's noise with a generator
seeded by ``[seed, stream, ...]``, so a training epoch can see fresh noise while the test
inputs stay fixed and every method is scored on the same ones. Targets are every node's
voltage magnitude (p.u.) and angle (degrees).

Missing meters are simulated the way the service sees them: a load's power measurement
is replaced by its training mean (the layout default) and its indicator set.

Splits::

    random         the paper's 90 % train / 10 % test at random; validation (for early
                   stopping) is a random share of the training part
    chronological  train on the first eleven months, test on the last one
    all            train on the whole year (validation share held out), no test rows
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from grid.calibration import STATE_KINDS
from grid.features import FEATURES, InputLayout
from grid.feeder import Feeder
from grid.measurements import MeasurementPlan, Scenario, load_scenario, make_plan
from training.profiles import STEP_MINUTES
from training.simulate import Truth

SPLITS = ("random", "chronological", "all")
# streams of the noise generator: seeded [seed, stream, epoch]
STREAM_TRAIN, STREAM_VAL, STREAM_TEST, STREAM_MISSING = 1, 2, 3, 4
_MIN_STD = 1e-6


@dataclass(frozen=True)
class Split:
    """Truth rows of each part of a split."""

    kind: str
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray

    def to_json(self) -> dict[str, object]:
        """Sizes and kind (the rows follow from kind, seed and the truth)."""
        return {"kind": self.kind, "train": int(self.train.size), "val": int(self.val.size),
                "test": int(self.test.size)}


def make_split(n_steps: int, kind: str = "random", seed: int = 0, test_fraction: float = 0.1,
               val_fraction: float = 0.1, start: str | None = None) -> Split:
    """Split ``n_steps`` truth rows into train, validation and test rows.

    Args:
        n_steps: rows of the truth.
        kind: ``random``, ``chronological`` or ``all`` (see the module docstring).
        seed: seed of the random choices.
        test_fraction: test share of the ``random`` split.
        val_fraction: share of the training part held out for validation.
        start: ISO timestamp of row 0 (for ``chronological``; 1 January when None).

    Raises:
        ValueError: unknown kind, or too few rows.
    """
    if kind not in SPLITS:
        raise ValueError(f"unknown split {kind!r}; expected one of {', '.join(SPLITS)}")
    rng = np.random.default_rng([seed, 77])
    rows = np.arange(n_steps)
    if kind == "random":
        perm = rng.permutation(n_steps)
        n_test = round(test_fraction * n_steps)
        test, rest = np.sort(perm[:n_test]), perm[n_test:]
    elif kind == "chronological":
        t0 = dt.datetime.fromisoformat(start) if start else dt.datetime(2023, 1, 1)
        last_month = dt.datetime(t0.year, 12, 1) if t0.month < 12 else t0
        cut = int((last_month - t0).total_seconds() // (STEP_MINUTES * 60))
        if not 0 < cut < n_steps:
            cut = round(n_steps * 11 / 12)
        test, rest = rows[cut:], rng.permutation(rows[:cut])
    else:
        test, rest = rows[:0], rng.permutation(n_steps)
    n_val = max(1, round(val_fraction * rest.size))
    if rest.size - n_val < 1:
        raise ValueError(f"{n_steps} steps are too few to split")
    return Split(kind, np.sort(rest[n_val:]), np.sort(rest[:n_val]), test)


@dataclass(frozen=True)
class Missing:
    """How many load (power) meters a drawn snapshot lacks.

    Attributes:
        share: probability that a snapshot misses any meter at all.
        max_count: upper bound of the number missing (uniform in 1..max_count).
        count: exactly this many in every snapshot (overrides share/max_count).
    """

    share: float = 0.0
    max_count: int = 0
    count: int | None = None

    @property
    def none(self) -> bool:
        """No meter is ever missing."""
        return (self.count or 0) == 0 and (self.share <= 0 or self.max_count <= 0)


@dataclass
class Dataset:
    """The truth of a feeder seen through a scenario's measurement plan.

    Attributes:
        feeder: the feeder.
        plan: the scenario's measurement plan.
        layout: input encoding; its defaults are the training means once
            :meth:`fit_normalization` ran.
        truth: the simulated truth.
        vm_pu: (steps, nodes) voltage magnitudes.
        va_deg: (steps, nodes) voltage angles.
        feature_mean: mean of every input column (indicators: 0).
        feature_std: scale of every input column (indicators: 1).
    """

    feeder: Feeder
    plan: MeasurementPlan
    layout: InputLayout
    truth: Truth
    vm_pu: np.ndarray
    va_deg: np.ndarray
    feature_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    feature_std: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def load(cls, model_dir: str | Path, scenario: str | Path | Scenario,
             truth: Truth | None = None) -> Dataset:
        """The truth under ``model_dir/truth`` (or ``truth``) through a scenario.

        Raises:
            DsseError: no truth, or a truth of another feeder.
        """
        from grid.errors import DsseError

        feeder = Feeder.load(model_dir)
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        plan = make_plan(feeder, sc)
        tr = truth if truth is not None else Truth.load(model_dir)
        sha = tr.metadata.get("feeder_sha256")
        if sha is not None and sha != feeder.sha256:
            raise DsseError(f"the truth under {model_dir} was simulated for another feeder "
                            f"(sha256 {sha[:12]}…): run 'dsse simulate {model_dir}' again")
        v = np.asarray(tr.voltages_pu)
        return cls(feeder=feeder, plan=plan, layout=InputLayout.from_plan(plan), truth=tr,
                   vm_pu=np.abs(v), va_deg=np.degrees(np.angle(v)))

    def with_truth(self, truth: Truth) -> Dataset:
        """The same plan, layout and normalization over another truth of the feeder.

        Raises:
            DsseError: the truth was simulated for another feeder.
        """
        from grid.errors import DsseError

        sha = truth.metadata.get("feeder_sha256")
        if sha is not None and sha != self.feeder.sha256:
            raise DsseError("the truth was simulated for another feeder")
        v = np.asarray(truth.voltages_pu)
        return replace(self, truth=truth, vm_pu=np.abs(v), va_deg=np.degrees(np.angle(v)))

    @property
    def steps(self) -> int:
        """Rows of the truth."""
        return int(self.vm_pu.shape[0])

    @property
    def n_loads_measured(self) -> int:
        """Power measurements in the layout (the meters that can go missing)."""
        return sum(1 for k in self.layout.kinds if k == "power")

    def split(self, kind: str = "random", seed: int = 0, val_fraction: float = 0.1) -> Split:
        """A split of this truth's rows (see :func:`make_split`)."""
        start = self.truth.metadata.get("profiles", {}).get("start")
        return make_split(self.steps, kind, seed, val_fraction=val_fraction, start=start)

    def fit_normalization(self, rows: np.ndarray, seed: int = 0) -> None:
        """Input means and scales from noisy training rows; the means become the defaults."""
        x = self.inputs(rows, seed=seed, stream=STREAM_TRAIN, epoch=10_000, normalized=False)
        nf = self.layout.n_features
        mean = x.astype(np.float64).mean(axis=0)
        std = x.astype(np.float64).std(axis=0)
        mean[nf:], std[nf:] = 0.0, 1.0
        std[:nf] = np.maximum(std[:nf], _MIN_STD * np.maximum(np.abs(mean[:nf]), 1.0))
        # a discrete state scales by at least one step: a state constant over the year (a
        # switch that never moved) would otherwise be divided by ~0 and turn float32
        # rounding into input (the guard catches the states training never saw)
        state = np.repeat([k in STATE_KINDS for k in self.layout.kinds],
                          [len(FEATURES[k]) for k in self.layout.kinds])
        std[:nf][state] = np.maximum(std[:nf][state], 1.0)
        self.set_normalization(mean, std)

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Take input means and scales fitted elsewhere; the means become the defaults."""
        self.feature_mean = np.asarray(mean, dtype=np.float64)
        self.feature_std = np.asarray(std, dtype=np.float64)
        nf = self.layout.n_features
        self.layout = replace(self.layout, defaults=self.feature_mean[:nf].copy())

    def missing_mask(self, n: int, missing: Missing, rng: np.random.Generator) -> np.ndarray:
        """(n, measurements) bool presence: some power meters dropped per ``missing``."""
        present = np.ones((n, len(self.layout.ids)), dtype=bool)
        if missing.none:
            return present
        loads = np.array([i for i, k in enumerate(self.layout.kinds) if k == "power"])
        if missing.count is not None:
            counts = np.full(n, min(missing.count, loads.size))
        else:
            hit = rng.random(n) < missing.share
            counts = np.where(hit, rng.integers(1, max(missing.max_count, 1) + 1, n), 0)
        keys = rng.random((n, loads.size))
        order = np.argsort(keys, axis=1)
        drop = np.arange(loads.size)[None, :] < counts[:, None]
        rows = np.repeat(np.arange(n), loads.size)
        present[rows[drop.ravel()], loads[order[drop]]] = False
        return present

    def inputs(self, rows: np.ndarray, seed: int = 0, stream: int = STREAM_TRAIN, epoch: int = 0,
               missing: Missing | None = None, normalized: bool = False) -> np.ndarray:
        """Encoded input vectors of truth rows with freshly drawn noise.

        Args:
            rows: truth rows.
            seed: noise seed; the generator is ``default_rng([seed, stream, epoch])``.
            stream: which stream (train, validation, test, ...).
            epoch: draw number within the stream.
            missing: meters to drop (replaced by the layout defaults, indicator set).
            normalized: return ``(x - mean) / std`` (after :meth:`fit_normalization`).

        Returns:
            (len(rows), layout.size) float32.
        """
        from training.snapshots import truth_states

        rng = np.random.default_rng([int(seed), int(stream), int(epoch)])
        t = self.truth
        vals, _ = self.plan.sample(np.asarray(t.voltages_pu[rows]),
                                   np.asarray(t.pmu_currents_a[rows]),
                                   np.asarray(t.load_p_kw[rows]),
                                   np.asarray(t.load_q_kvar[rows]), rng,
                                   states=truth_states(t, rows))
        present = None
        if missing is not None and not missing.none:
            present = self.missing_mask(len(rows), missing, rng)
        x = self.layout.encode_channels(self.plan, vals, present)
        if normalized:
            x = self.normalize(x)
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Raw input vectors to normalized ones."""
        if self.feature_mean.size != self.layout.size:
            raise RuntimeError("fit_normalization has not run")
        return ((x - self.feature_mean) / self.feature_std).astype(np.float32)

    def targets(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vm_pu, va_deg) of truth rows, each (len(rows), nodes)."""
        return self.vm_pu[rows], self.va_deg[rows]

    def input_features(self) -> list[tuple[str, str]]:
        """(measurement id, feature) of every input column, indicators last."""
        return list(self.layout.features) + [(mid, "missing") for mid in self.layout.ids]

    def power_feature_columns(self) -> np.ndarray:
        """Input columns of power features (what a missing meter replaces)."""
        cols = []
        k = 0
        for kind in self.layout.kinds:
            n = len(FEATURES[kind])
            if kind == "power":
                cols.extend(range(k, k + n))
            k += n
        return np.asarray(cols, dtype=int)


def truth_sha256(truth: Truth, rows: Sequence[int] | np.ndarray | None = None) -> str:
    """Content hash of the truth arrays (optionally of some rows only)."""
    h = hashlib.sha256()
    sel = slice(None) if rows is None else np.asarray(rows)
    for name in ("voltages_pu", "pmu_currents_a", "load_p_kw", "load_q_kvar"):
        arr = np.ascontiguousarray(np.asarray(getattr(truth, name))[sel])
        h.update(name.encode())
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()
