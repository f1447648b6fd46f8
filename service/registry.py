"""The feeders the service answers for, loaded once from the models folder.

Every ``<models>/<feeder>/`` folder is one entry:

    feeder.json + p2n2.onnx + manifest.json   available, methods auto, p2n2, wls
    feeder.json alone                         available, methods auto, wls ("no P2N2 model")
    anything broken or mismatched             unavailable, with the reason

A model file without its partner, a manifest that disagrees with the feeder or the ONNX
graph, or an unreadable feeder make that feeder unavailable (a half-deployed model is a
mistake to surface, not to paper over with WLS); the other feeders are served.

**One model per measurement plan.** Beside the default model a folder may hold models
trained for other plans of the operator (``manifest.<plan>.json`` + the ONNX file it
names, e.g. ``p2n2.scenario-2.onnx``). Each snapshot is then estimated by the model
trained for its plan (:class:`PlanModels`): the one whose inputs and sigmas match the
snapshot (its power measurements' relative sigmas within a factor
:data:`SIGMA_MATCH` of the model's plan) with the smallest calibrated expected error
(sum of its nodes' squared sigmas, grown for the inputs it would impute). The answer's
``model`` names the model's scenario and why it was chosen.
"""

from __future__ import annotations

import logging
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import DsseError
from grid.estimate import Estimate, warm_json
from grid.features import FEATURES
from grid.feeder import Feeder
from grid.measurements import (
    Measurement,
    MeasurementBlock,
    MeasurementLayout,
    MeasurementPlan,
    load_scenario,
    make_plan,
)
from service import _p2n2_kernels, _policy_kernels
from service.p2n2 import MANIFEST, ONNX_FILE, P2N2Model
from service.snapshot import SnapshotParser
from service.templates import SnapshotTemplates

SIGMA_MATCH = 1.25
"""A snapshot's pseudo-measurement sigmas match a plan's when their median ratio (relative
sigma of the snapshot's power measurements over the plan's) lies within 1/1.25..1.25."""
_NO_CALIBRATION = 1e9  # expected error of a model without calibration: chosen last


log = logging.getLogger("dsse.service")


@dataclass
class FeederEntry:
    """One feeder as the service serves it.

    Attributes:
        name: the feeder's name (its folder's name).
        path: its folder.
        feeder: the feeder, None when unreadable.
        model: its P2N2 model (a :class:`PlanModels` where the folder holds models for
            several plans), None without one.
        plan: the measurement plan of the model's scenario (scenario 1 without a model);
            its sigmas fill those a snapshot leaves out.
        parser: the snapshot parser.
        templates: the bodies the estimate route reads without decoding them
            (:mod:`service.templates`).
        reason: why it is unavailable or why a method is missing; "" when complete.
    """

    name: str
    path: Path
    feeder: Feeder | None = None
    model: P2N2Model | PlanModels | None = None
    plan: MeasurementPlan | None = None
    parser: SnapshotParser | None = None
    templates: SnapshotTemplates = field(default_factory=SnapshotTemplates)
    reason: str = ""

    @property
    def available(self) -> bool:
        """Whether estimates can be asked of it."""
        return self.parser is not None

    @property
    def methods(self) -> list[str]:
        """Methods it can answer with."""
        if not self.available:
            return []
        return ["auto", "p2n2", "wls"] if self.model is not None else ["auto", "wls"]

    def status(self) -> dict[str, Any]:
        """Its state as the API reports it."""
        return {"name": self.name, "available": self.available, "methods": self.methods,
                "reason": self.reason or None}


@dataclass
class Registry:
    """Every feeder folder found under the models folder."""

    models_dir: Path
    entries: dict[str, FeederEntry] = field(default_factory=dict)

    @classmethod
    def load(cls, models_dir: str | Path, max_measurements: int, onnx_threads: int = 1,
             onnx_batch_threads: int = 1) -> Registry:
        """Load every feeder folder; problems mark a feeder unavailable, never raise."""
        root = Path(models_dir)
        reg = cls(models_dir=root)
        if not root.is_dir():
            log.error("models folder %s does not exist", root)
            return reg
        for d in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
            entry = load_entry(d, max_measurements, onnx_threads, onnx_batch_threads)
            reg.entries[entry.name] = entry
            if entry.available:
                log.info("feeder %s: methods %s%s", entry.name, ", ".join(entry.methods),
                         f" ({entry.reason})" if entry.reason else "")
            else:
                log.error("feeder %s unavailable: %s", entry.name, entry.reason)
        return reg

    @property
    def ready(self) -> bool:
        """At least one feeder can be estimated."""
        return any(e.available for e in self.entries.values())

    def problems(self) -> list[str]:
        """Why feeders are unavailable, one line each."""
        out = [f"{e.name}: {e.reason}" for e in self.entries.values() if not e.available]
        if not self.entries:
            out.append(f"no feeder folders in {self.models_dir}")
        return out


def load_entry(folder: Path, max_measurements: int, onnx_threads: int = 1,
               onnx_batch_threads: int = 1) -> FeederEntry:
    """One feeder folder as an entry (unavailable with the reason where it is unusable)."""
    entry = FeederEntry(name=folder.name, path=folder)
    try:
        feeder = Feeder.load(folder)
        if feeder.name != folder.name:
            raise DsseError(f"feeder.json names feeder {feeder.name!r} but its folder is "
                            f"{folder.name!r}")
        has_onnx = (folder / ONNX_FILE).is_file()
        has_manifest = (folder / MANIFEST).is_file()
        model = None
        if has_onnx or has_manifest:
            if not has_manifest:
                raise DsseError(f"{folder / ONNX_FILE} has no {MANIFEST} beside it")
            model = P2N2Model(folder, feeder, intra_op_num_threads=onnx_threads,
                              batch_threads=onnx_batch_threads)
            plan = model.plan
            others = [P2N2Model(folder, feeder, manifest_path=p,
                                intra_op_num_threads=onnx_threads,
                                batch_threads=onnx_batch_threads)
                      for p in sorted(folder.glob("manifest.*.json"))]
            if others:
                model = PlanModels([model, *others])  # type: ignore[assignment]
        else:
            plan = make_plan(feeder, load_scenario("1"))
            entry.reason = "no P2N2 model"
        entry.feeder, entry.model, entry.plan = feeder, model, plan
        entry.parser = SnapshotParser(feeder, plan, max_measurements)
        _warm_wls(feeder, plan)
        warm_json(feeder)
        _policy_kernels.warm()
    except (DsseError, OSError) as exc:
        entry.feeder = entry.model = entry.plan = entry.parser = None
        entry.reason = str(exc)
    return entry


def _warm_wls(feeder: Feeder, plan: MeasurementPlan) -> None:
    """Build WLS's structure for the plan's layout now, not on the first request."""
    from grid.wls import estimator_for, warm_up

    try:
        estimator_for(feeder, plan.measurements)
        warm_up(feeder, plan)
    except DsseError as exc:  # the plan's layout is not one WLS can take: found per request
        log.info("feeder %s: no WLS warm-up (%s)", feeder.name, exc)


@dataclass(frozen=True)
class _Fit:
    """How one model fits one measurement layout."""

    imputed: int
    ignored: int
    power_value: np.ndarray  # positions in a row of values of the model's power inputs
    power_sigma: np.ndarray  # positions of their sigmas
    plan_rel_sigma: np.ndarray  # the model's plan's relative sigma of each


class PlanModels:
    """The P2N2 models of one feeder, one per measurement plan; each snapshot to its own.

    It answers what :class:`~service.policy.NeuralModel` asks, sending every snapshot to
    the model :meth:`pick` chooses. The first model is the default (the folder's
    ``manifest.json``): its plan fills the sigmas a snapshot leaves out.

    Attributes:
        models: the models, the default first.
        names: each model's scenario name.
    """

    def __init__(self, models: Sequence[P2N2Model]) -> None:
        self.models = list(models)
        self.names = [m.plan.scenario.name for m in self.models]
        if len(set(self.names)) != len(self.names):
            raise DsseError(f"two models are trained for the same plan: {self.names}")
        self._fits: weakref.WeakKeyDictionary[MeasurementLayout, list[_Fit]] = \
            weakref.WeakKeyDictionary()
        self._expected = [float(np.square(m.calibration.sigma_vm_pu).sum())
                          if m.calibration is not None else _NO_CALIBRATION
                          for m in self.models]
        self._last_pick: tuple[Sequence[Measurement], tuple[int, str]] | None = None
        none = np.zeros(0, dtype=np.intp)  # the kernel loaded now, not by the first request
        _p2n2_kernels.sigma_ratio(np.zeros(1), np.ones(1), none, none, np.zeros(0))

    # what the service reads of its model: the default's
    @property
    def default(self) -> P2N2Model:
        """The folder's default model."""
        return self.models[0]

    @property
    def plan(self) -> MeasurementPlan:
        """The default model's plan."""
        return self.default.plan

    @property
    def info(self) -> dict[str, Any]:
        """The default model's identity, and the plans served."""
        return {**self.default.info, "plans": list(self.names)}

    @property
    def batcher(self) -> Any:
        """The default model's inference batcher."""
        return self.default.batcher

    @property
    def input_ids(self) -> tuple[str, ...]:
        """The default model's inputs."""
        return self.default.input_ids

    # --- choosing --------------------------------------------------------------------------

    def _fit(self, model: P2N2Model, ids: Sequence[str], kinds: Sequence[str],
             value_offsets: Sequence[int], sigma_offsets: Sequence[int]) -> _Fit:
        index = {mid: i for i, mid in enumerate(model.input_ids)}
        by_id = model.plan.by_id()
        found = 0
        ignored = 0
        pv: list[int] = []
        ps: list[int] = []
        rel: list[float] = []
        for mid, kind, vo, so in zip(ids, kinds, value_offsets, sigma_offsets, strict=True):
            if mid in index:
                found += 1
                if kind == "power":
                    pv.append(vo)
                    ps.append(so)
                    rel.append(by_id[mid].rel_sigma)
            elif FEATURES[kind]:
                ignored += 1
        return _Fit(len(index) - found, ignored, np.asarray(pv, dtype=np.intp),
                    np.asarray(ps, dtype=np.intp), np.asarray(rel))

    def _fits_of(self, ms: Sequence[Measurement]) -> tuple[list[_Fit], np.ndarray, np.ndarray]:
        """Each model's fit to the snapshot's layout, and the snapshot's values and sigmas."""
        if isinstance(ms, MeasurementBlock):
            lay = ms.layout
            fits = self._fits.get(lay)
            if fits is None:
                fits = [self._fit(m, lay.ids, lay.kinds, lay.value_offsets[:-1],
                                  lay.sigma_offsets[:-1]) for m in self.models]
                self._fits[lay] = fits
            return fits, np.asarray(ms.values, dtype=float), np.asarray(ms.sigmas, dtype=float)
        ids = [m.id for m in ms]
        kinds = [m.kind for m in ms]
        vals = [v for m in ms for v in m.values]
        sigs = [v for m in ms for v in m.sigmas]
        vo = np.cumsum([0] + [len(m.values) for m in ms])[:-1].tolist()
        so = np.cumsum([0] + [len(m.sigmas) for m in ms])[:-1].tolist()
        fits = [self._fit(m, ids, kinds, vo, so) for m in self.models]
        return fits, np.asarray(vals, dtype=float), np.asarray(sigs, dtype=float)

    def pick(self, ms: Sequence[Measurement]) -> tuple[int, str]:
        """The model for a snapshot, and why (see the module docstring).

        The last snapshot's choice is kept: a request asks for it twice (its check, then
        its estimate), and the pick was an eighth of a P2N2 request's time in the server.
        """
        last = self._last_pick
        if last is not None and last[0] is ms:
            return last[1]
        fits, vals, sigs = self._fits_of(ms)
        best: tuple[bool, float] | None = None
        choice, how = 0, (True, 1.0, 0.0)
        for k, (model, fit) in enumerate(zip(self.models, fits, strict=True)):
            # compiled: as NumPy calls the three plans' ratios made a pick 19 µs, now 8
            ratio = _p2n2_kernels.sigma_ratio(vals, sigs, fit.power_value, fit.power_sigma,
                                              fit.plan_rel_sigma)
            matched = 1 / SIGMA_MATCH <= ratio <= SIGMA_MATCH
            expected = self._expected[k]
            if fit.imputed and model.calibration is not None:
                expected *= float(model.calibration.scale_for_missing(
                    np.asarray([fit.imputed]))[0][0]) ** 2
            key = (not matched, expected)
            if best is None or key < best:
                best, choice, how = key, k, (matched, ratio, expected)
        matched, ratio, expected = how
        fit = fits[choice]
        why = (f"model for {self.names[choice]}: its plan's sigmas "
               f"{'match' if matched else 'are the nearest to'} the snapshot's "
               f"(ratio {ratio:.2f}); expected error {expected:.3g} p.u.^2 with "
               f"{fit.imputed} input(s) imputed, {fit.ignored} ignored")
        out = (choice, why)
        self._last_pick = (ms, out)
        return out

    # --- estimating ------------------------------------------------------------------------

    def check(self, measurements: Sequence[Measurement], allow_unknown: bool) -> None:
        """The chosen model's check (see :meth:`P2N2Model.check`).

        A block whose layout every model accepts passes without a pick (the checks are
        kept per layout, the pick reads the numbers): a batch's rows are then picked once,
        for their estimates, not twice.
        """
        if isinstance(measurements, MeasurementBlock) and not any(
                m.layout_problems(measurements.layout, allow_unknown) for m in self.models):
            return
        self.models[self.pick(measurements)[0]].check(measurements, allow_unknown)

    def _groups(self, batch: Sequence[Sequence[Measurement]]) -> tuple[
            dict[int, list[int]], list[str]]:
        groups: dict[int, list[int]] = {}
        whys: list[str] = []
        for b, ms in enumerate(batch):
            k, why = self.pick(ms)
            groups.setdefault(k, []).append(b)
            whys.append(why)
        return groups, whys

    @staticmethod
    def _name(outs: list[Estimate | DsseError], rows: list[int], whys: list[str]) -> None:
        for b in rows:
            o = outs[b]
            if isinstance(o, Estimate) and o.model is not None:
                o.model["choice"] = whys[b]

    def estimate_many(self, batch: Sequence[Sequence[Measurement]]) -> list[
            Estimate | DsseError]:
        """Each snapshot estimated by its plan's model (one inference per model used)."""
        groups, whys = self._groups(batch)
        outs: list[Estimate | DsseError] = [DsseError("")] * len(batch)
        for k, rows in groups.items():
            for b, o in zip(rows, self.models[k].estimate_many([batch[b] for b in rows]),
                            strict=True):
                outs[b] = o
            self._name(outs, rows, whys)
        return outs

    async def estimate_many_async(self, batch: Sequence[Sequence[Measurement]]) -> list[
            Estimate | DsseError]:
        """:meth:`estimate_many` on the event loop (each model's batcher)."""
        groups, whys = self._groups(batch)
        outs: list[Estimate | DsseError] = [DsseError("")] * len(batch)
        for k, rows in groups.items():
            res = await self.models[k].estimate_many_async([batch[b] for b in rows])
            for b, o in zip(rows, res, strict=True):
                outs[b] = o
            self._name(outs, rows, whys)
        return outs
