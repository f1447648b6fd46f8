"""The feeders the service answers for, loaded once from the models folder.

Every ``<models>/<feeder>/`` folder is one entry:

    feeder.json + p2n2.onnx + manifest.json   available, methods auto, p2n2, wls
    feeder.json alone                         available, methods auto, wls ("no P2N2 model")
    anything broken or mismatched             unavailable, with the reason

A model file without its partner, a manifest that disagrees with the feeder or the ONNX
graph, or an unreadable feeder make that feeder unavailable (a half-deployed model is a
mistake to surface, not to paper over with WLS); the other feeders are served.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from grid.errors import DsseError
from grid.feeder import Feeder
from grid.measurements import MeasurementPlan, load_scenario, make_plan
from service.p2n2 import MANIFEST, ONNX_FILE, P2N2Model
from service.snapshot import SnapshotParser

log = logging.getLogger("dsse.service")


@dataclass
class FeederEntry:
    """One feeder as the service serves it.

    Attributes:
        name: the feeder's name (its folder's name).
        path: its folder.
        feeder: the feeder, None when unreadable.
        model: its P2N2 model, None without one.
        plan: the measurement plan of the model's scenario (scenario 1 without a model);
            its sigmas fill those a snapshot leaves out.
        parser: the snapshot parser.
        reason: why it is unavailable or why a method is missing; "" when complete.
    """

    name: str
    path: Path
    feeder: Feeder | None = None
    model: P2N2Model | None = None
    plan: MeasurementPlan | None = None
    parser: SnapshotParser | None = None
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
        else:
            plan = make_plan(feeder, load_scenario("1"))
            entry.reason = "no P2N2 model"
        entry.feeder, entry.model, entry.plan = feeder, model, plan
        entry.parser = SnapshotParser(feeder, plan, max_measurements)
        _warm_wls(feeder, plan)
    except (DsseError, OSError) as exc:
        entry.feeder = entry.model = entry.plan = entry.parser = None
        entry.reason = str(exc)
    return entry


def _warm_wls(feeder: Feeder, plan: MeasurementPlan) -> None:
    """Build WLS's structure for the plan's layout now, not on the first request."""
    from grid.wls import estimator_for

    try:
        estimator_for(feeder, plan.measurements)
    except DsseError as exc:  # the plan's layout is not one WLS can take: found per request
        log.info("feeder %s: no WLS warm-up (%s)", feeder.name, exc)
