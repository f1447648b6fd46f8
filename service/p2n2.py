"""The P2N2 estimator as the service runs it: an ONNX session and its manifest.

``manifest.json`` (written by the training's export) says what the network eats and
gives: the input layout (measurement ids, features, defaults for missing ones), the
node order of the outputs, the scenario it was trained on, and the hashes of the
feeder and of the ONNX file. Loading checks all of it against the feeder, so a model
trained on another feeder, or a file changed since export, is refused with the reason.

With a ``calibration`` in the manifest (:mod:`grid.calibration`, written by the
training's export or ``dsse calibrate``) every answer carries per-node sigmas: the
calibrated ones, grown for imputed inputs, and widened with an ``input_out_of_range``
warning for each input outside the training range. Without one an answer carries an
``uncalibrated`` warning instead.

The network's input ``x`` is float32 ``(batch, input_size)`` exactly as
:meth:`grid.features.InputLayout.encode` builds it (normalisation is in the graph); its
outputs ``vm_pu`` and ``va_deg`` are ``(batch, nodes)`` in feeder node order.
"""

from __future__ import annotations

import json
import threading
import time
import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from grid.calibration import Calibration
from grid.errors import DsseError, InvalidMeasurement, InvalidScenario, ModelError
from grid.estimate import Estimate
from grid.features import FEATURES, InputLayout, channels_to_features
from grid.feeder import Feeder
from grid.measurements import (
    Measurement,
    MeasurementBlock,
    MeasurementLayout,
    MeasurementPlan,
    Scenario,
    make_plan,
)
from grid.util import file_sha256
from service import _p2n2_kernels
from service.batching import InferenceBatcher

FORMAT = "dsse-p2n2/1"
MANIFEST = "manifest.json"
ONNX_FILE = "p2n2.onnx"
_F32_MAX = float(np.finfo(np.float32).max)


# One inference slower than this (at batch size one) runs in the batcher's own thread,
# so that the event loop parses other requests meanwhile. Measured under load (8
# connections, one worker), the hand-off to that thread and back through the GIL costs
# more than a 0.2 ms inference saves: faster models are batched on the loop.
THREADED_MIN_US = 1000.0
# Batches of this many rows or more run on the session with ``batch_threads`` threads.
BATCH_SESSION_MIN_ROWS = 64


@dataclass
class _Prepared:
    """Snapshots encoded for one inference: the rows the model can take, and the rest."""

    t0: float
    x: np.ndarray  # the inputs of the snapshots in ok
    ok: list[int]
    out: list[Estimate | DsseError]  # the refused snapshots' errors (placeholders for ok)
    imputed: list[list[str]]
    ignored: list[list[str]]
    outside: bool  # whether an input of these rows leaves the guard's range


@dataclass(frozen=True, eq=False)
class _Encoding:
    """How every snapshot of one layout becomes the network's input.

    Positions index a row of the layout's values; columns index the input vector.
    A row starts as ``base``: the defaults, with the indicator of every input present
    cleared. Phasors give their rectangular parts at ``phasor_column`` and
    ``imag_column`` (the next one); powers and magnitudes are copied.
    """

    magnitude: np.ndarray
    angle: np.ndarray
    phasor_column: np.ndarray
    imag_column: np.ndarray
    raw_position: np.ndarray
    raw_column: np.ndarray
    base: np.ndarray
    none_given: bool  # no input of the model is in the layout
    imputed: tuple[str, ...]
    ignored: tuple[str, ...]



_SESSIONS: weakref.WeakValueDictionary[tuple[str, int], ort.InferenceSession] = \
    weakref.WeakValueDictionary()
_SESSIONS_LOCK = threading.Lock()


def _shared_session(path: Path, sha256: str, threads: int) -> ort.InferenceSession:
    """The onnxruntime session of the graph with this SHA-256 and thread count.

    Models whose ONNX files are the same bytes (feeders of one design, copies) share one
    session, as long as one of them lives: onnxruntime's ``run`` may be called from
    several threads at once, and the graph holds no state between calls.

    Raises:
        ModelError: onnxruntime cannot load the file.
    """
    key = (sha256, threads)
    with _SESSIONS_LOCK:
        sess = _SESSIONS.get(key)
        if sess is not None:
            return sess
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            sess = ort.InferenceSession(str(path), sess_options=opts,
                                        providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ModelError(f"{path}: onnxruntime cannot load it: {exc}") from exc
        _SESSIONS[key] = sess
        return sess

class P2N2Model:
    """A trained P2N2 network for one feeder, ready to estimate.

    Args:
        model_dir: folder holding ``manifest.json`` and the ONNX file it names.
        feeder: the feeder the model must have been trained on.
        manifest_path: another manifest file (default ``model_dir/manifest.json``).
        onnx_path: another ONNX file (default: the manifest's ``onnx.file`` in ``model_dir``).
        intra_op_num_threads: onnxruntime threads for one inference.
        batch_threads: onnxruntime threads for an inference of ``BATCH_SESSION_MIN_ROWS``
            rows or more (a second session where it differs).

    Attributes:
        manifest: the manifest document.
        layout: the input layout.
        plan: the measurement plan of the model's scenario on the feeder.
        info: the model's identity as estimates report it (arch, version, sha256, scenario).
        inference_us: median time of one inference of one snapshot, measured at load.
        batcher: stacks concurrent requests' inferences for :meth:`estimate_many_async`:
            on the event loop, or in its own thread for a model whose one inference takes
            longer than ``THREADED_MIN_US``.

    Raises:
        ModelError: a file is missing or unreadable, or the manifest disagrees with the
            feeder or the ONNX graph (every problem is named).
    """

    def __init__(self, model_dir: str | Path, feeder: Feeder, *,
                 manifest_path: str | Path | None = None, onnx_path: str | Path | None = None,
                 intra_op_num_threads: int = 1, batch_threads: int = 1) -> None:
        self.feeder = feeder
        model_dir = Path(model_dir)
        mpath = Path(manifest_path) if manifest_path else model_dir / MANIFEST
        self.manifest = _read_manifest(mpath)
        onnx_doc = self.manifest.get("onnx") if isinstance(self.manifest.get("onnx"), dict) else {}
        self.onnx_path = Path(onnx_path) if onnx_path else model_dir / str(
            onnx_doc.get("file", ONNX_FILE))
        self.input_name: str = str(onnx_doc.get("input", "x"))
        outs = onnx_doc.get("outputs", ["vm_pu", "va_deg"])
        self.output_names: list[str] = [str(o) for o in outs] if isinstance(outs, list) else []
        self.plan, self.layout = self._check_manifest(mpath)
        if not self.onnx_path.is_file():
            raise ModelError(f"{mpath}: no ONNX file at {self.onnx_path}")
        self.sha256 = file_sha256(self.onnx_path)
        if onnx_doc.get("sha256") != self.sha256:
            raise ModelError(f"{self.onnx_path}: SHA-256 {self.sha256} differs from the "
                             f"manifest's {onnx_doc.get('sha256')!r}; the file changed after "
                             "export")
        self.session = self._open_session(intra_op_num_threads)
        # rows are computed alike whatever the threads: a batch answers as single calls do
        self.batch_session = (self.session if batch_threads <= intra_op_num_threads
                              else self._open_session(batch_threads))
        self.info: dict[str, Any] = {
            "arch": self.manifest.get("arch", "p2n2"),
            "version": self.manifest.get("version"),
            "sha256": self.sha256,
            "scenario": self.plan.scenario.name,
        }
        try:
            self.calibration: Calibration | None = Calibration.from_manifest(
                self.manifest, feeder.n_nodes, [f for _, f in self.layout.features])
        except (ValueError, TypeError) as exc:
            raise ModelError(f"{mpath}: calibration: {exc}") from exc
        cal = self.calibration
        # float32 bounds of the guard (the encoded inputs are float32); none without a range
        self._hi_margin = self._lo_margin = np.zeros(0, dtype=np.float32)
        if cal is not None:
            self._sigma_vm = cal.sigma_vm_pu.copy()
            self._sigma_va = cal.sigma_va_deg.copy()
            self._sigma_vm.flags.writeable = self._sigma_va.flags.writeable = False
            if cal.lo is not None:
                margin = cal.margins() * cal.std  # type: ignore[operator]
                self._hi_margin = (cal.hi + margin).astype(np.float32)  # type: ignore[operator]
                self._lo_margin = (cal.lo - margin).astype(np.float32)  # type: ignore[operator]
        self._prepare_encoding()
        self._smoke_test()

    # --- loading -------------------------------------------------------------------------

    def _check_manifest(self, mpath: Path) -> tuple[MeasurementPlan, InputLayout]:
        m, f = self.manifest, self.feeder
        problems: list[str] = []
        if m.get("format") != FORMAT:
            problems.append(f"format is {m.get('format')!r}, expected {FORMAT!r}")
        if m.get("feeder") != f.name:
            problems.append(f"model is for feeder {m.get('feeder')!r}, not {f.name!r}")
        if m.get("feeder_sha256") != f.sha256:
            problems.append("feeder_sha256 differs from this feeder.json's hash "
                            f"({str(m.get('feeder_sha256'))[:12]}… vs {f.sha256[:12]}…): "
                            "the model was trained on another version of the feeder")
        outputs = m.get("outputs")
        nodes = outputs.get("nodes") if isinstance(outputs, dict) else None
        if nodes != f.nodes:
            problems.append("outputs.nodes is not the feeder's node order")
        if self.output_names[:2] != ["vm_pu", "va_deg"] or len(self.output_names) != 2:
            problems.append(f"onnx.outputs must be ['vm_pu', 'va_deg'], got {self.output_names!r}")
        plan: MeasurementPlan | None = None
        try:
            sc = m.get("scenario")
            if not isinstance(sc, dict):
                raise InvalidScenario("scenario must be a mapping")
            plan = make_plan(f, Scenario.from_dict(sc, "manifest scenario"))
        except InvalidScenario as exc:
            problems.append(f"scenario: {exc}")
        inputs = m.get("inputs")
        layout: InputLayout | None = None
        if not isinstance(inputs, list) or not inputs:
            problems.append("inputs must be a non-empty list")
        else:
            problems += _check_inputs(f, plan, inputs)
            if not problems:
                layout = InputLayout.from_manifest(inputs)
                if m.get("input_size") != layout.size:
                    problems.append(f"input_size is {m.get('input_size')!r} but the inputs give "
                                    f"{layout.size} (features + one indicator per input)")
        if problems or plan is None or layout is None:
            raise ModelError(f"{mpath}: " + "; ".join(problems))
        return plan, layout

    def _open_session(self, threads: int) -> ort.InferenceSession:
        sess = _shared_session(self.onnx_path, self.sha256, threads)
        problems = []
        ins = sess.get_inputs()
        if len(ins) != 1 or ins[0].name != self.input_name:
            problems.append(f"the graph's inputs are {[i.name for i in ins]}, expected "
                            f"[{self.input_name!r}]")
        else:
            shape = ins[0].shape
            if ins[0].type != "tensor(float)":
                problems.append(f"input {self.input_name!r} is {ins[0].type}, expected float32")
            if len(shape) != 2 or (isinstance(shape[1], int) and shape[1] != self.layout.size):
                problems.append(f"input {self.input_name!r} has shape {shape}, expected "
                                f"[batch, {self.layout.size}]")
        outs = {o.name: o for o in sess.get_outputs()}
        for name in self.output_names:
            if name not in outs:
                problems.append(f"the graph has no output {name!r} (it has {sorted(outs)})")
            elif len(outs[name].shape) != 2 or (isinstance(outs[name].shape[1], int)
                                                 and outs[name].shape[1] != self.feeder.n_nodes):
                problems.append(f"output {name!r} has shape {outs[name].shape}, expected "
                                f"[batch, {self.feeder.n_nodes}]")
        if problems:
            raise ModelError(f"{self.onnx_path}: " + "; ".join(problems))
        return sess

    def _prepare_encoding(self) -> None:
        lay = self.layout
        self._index: dict[str, int] = {mid: i for i, mid in enumerate(lay.ids)}
        # per measurement layout, as long as the layout lives (parsers intern them)
        self._checked: weakref.WeakKeyDictionary[MeasurementLayout, dict[bool, list[str]]] = \
            weakref.WeakKeyDictionary()
        self._encodings: weakref.WeakKeyDictionary[MeasurementLayout, _Encoding | None] = \
            weakref.WeakKeyDictionary()
        widths = [len(FEATURES[k]) for k in lay.kinds]
        self._offset = np.concatenate([[0], np.cumsum(widths)]).astype(int)
        self._base = np.concatenate([lay.defaults, np.ones(len(lay.ids))]).astype(float)
        self._kinds: list[str] = sorted(set(lay.kinds))
        self._kind_code = np.asarray([self._kinds.index(k) for k in lay.kinds], dtype=int)
        by_id = {item["id"]: item for item in self.manifest["inputs"]}
        self._expect: dict[str, tuple[str, str, str | None, str | None]] = {}
        for mid, kind in zip(lay.ids, lay.kinds, strict=True):
            item = by_id[mid]
            element = item.get("load") if kind == "power" else item.get("element")
            phase = item.get("phase") if kind not in ("power", "zero_injection") else None
            self._expect[mid] = (kind, item["bus"], phase, element)

    def _smoke_test(self) -> None:
        x = self._base[None, :].astype(np.float32)
        try:
            vm, va = self._run(x)
        except Exception as exc:
            raise ModelError(f"{self.onnx_path}: a test inference failed: {exc}") from exc
        if vm.shape != (1, self.feeder.n_nodes) or va.shape != vm.shape:
            raise ModelError(f"{self.onnx_path}: outputs have shapes {vm.shape} and {va.shape}, "
                             f"expected (1, {self.feeder.n_nodes})")
        times = []
        for _ in range(15):
            t0 = time.perf_counter()
            self._run(x)
            times.append(time.perf_counter() - t0)
        self.inference_us = float(np.median(times)) * 1e6
        self._warm_kernels(vm, va)
        self.batcher = InferenceBatcher(self._run, threaded=self.inference_us > THREADED_MIN_US,
                                        name=f"p2n2-{self.feeder.name}")

    def _warm_kernels(self, vm: np.ndarray, va: np.ndarray) -> None:
        """Load (the first time: compile, some seconds) the kernels around the inference.

        With arguments of the types requests give them, so that the first request does
        not wait for them.
        """
        none = np.zeros(0, dtype=np.intp)
        base = self._base.copy()
        base.flags.writeable = False  # as an encoding's base
        _p2n2_kernels.encode_one(np.zeros(1), base, none, none, none, none, none, none,
                                 self._hi_margin, self._lo_margin)
        _p2n2_kernels.fill_rows(np.zeros((1, 1)), self._base[None, :].copy(), none, none,
                                none, none, none, none)
        _p2n2_kernels.leaves_range(np.zeros((1, 1), dtype=np.float32), self._hi_margin,
                                   self._lo_margin)
        _p2n2_kernels.decode_rows(vm, va)

    # --- estimating ----------------------------------------------------------------------

    @property
    def input_ids(self) -> tuple[str, ...]:
        """Ids of the measurements the network uses, in input order."""
        return self.layout.ids

    def check(self, measurements: Sequence[Measurement], allow_unknown: bool) -> None:
        """Refuse measurements that would feed the network something other than it learnt.

        A measurement whose id is an input of the model must be that input (kind, bus,
        phase, load or element); one the model does not know is refused unless
        ``allow_unknown`` (then it is reported as ignored). The verdict depends on the
        layout only, so it is kept per layout for measurement blocks.

        Raises:
            InvalidMeasurement: naming every such measurement.
        """
        if isinstance(measurements, MeasurementBlock):
            problems = self.layout_problems(measurements.layout, allow_unknown)
        else:
            problems = self._problems(((m.id, m.kind, m.bus, m.phase, m.element)
                                       for m in measurements), allow_unknown)
        if problems:
            raise InvalidMeasurement(problems)

    def layout_problems(self, layout: MeasurementLayout, allow_unknown: bool) -> list[str]:
        """What :meth:`check` refuses in a block of this layout (kept per layout)."""
        verdicts = self._checked.get(layout)
        if verdicts is None:
            verdicts = self._checked.setdefault(layout, {})
        problems = verdicts.get(allow_unknown)
        if problems is None:
            problems = verdicts.setdefault(allow_unknown,
                                           self._problems(layout.key, allow_unknown))
        return problems

    def _problems(self, places: Iterable[tuple[Any, ...]], allow_unknown: bool) -> list[str]:
        """What :meth:`check` refuses, from each measurement's (id, kind, bus, phase, element)."""
        problems: list[str] = []
        expect = self._expect
        for mid, *got in places:
            want = expect.get(mid)
            if want is None:
                if not allow_unknown and FEATURES[got[0]]:
                    problems.append(f"measurement {mid!r}: not an input of the P2N2 model "
                                    f"(trained on {self.plan.scenario.name}); send it with "
                                    "method auto or wls, or leave it out")
                continue
            if tuple(got) != want:
                problems.append(f"measurement {mid!r}: is {_where(tuple(got))} but the "
                                f"model's input {mid!r} is {_where(want)}")
        return problems

    def _encoding(self, layout: MeasurementLayout) -> _Encoding | None:
        """How snapshots of ``layout`` become network inputs, worked out once per layout.

        None where a measurement reuses an input's id with another kind: the generic
        path (and :meth:`check`) decide about those.
        """
        enc = self._encodings.get(layout, False)
        if enc is not False:
            return enc  # type: ignore[return-value]
        index, kinds = self._index, self.layout.kinds
        mag: list[int] = []
        ang: list[int] = []
        col: list[int] = []
        raw_pos: list[int] = []
        raw_col: list[int] = []
        present: list[int] = []
        ignored: list[str] = []
        found: dict[int, None] = {}
        ok = True
        for k, (mid, kind) in enumerate(zip(layout.ids, layout.kinds, strict=True)):
            i = index.get(mid)
            if i is None:
                if FEATURES[kind]:
                    ignored.append(mid)
                continue
            if kinds[i] != kind:
                ok = False
                break
            v0, start = layout.value_offsets[k], int(self._offset[i])
            if kind in ("voltage_phasor", "current_phasor"):
                mag.append(v0)
                ang.append(v0 + 1)
                col.append(start)
            else:
                n = len(FEATURES[kind])
                raw_pos.extend(range(v0, v0 + n))
                raw_col.extend(range(start, start + n))
            present.append(self.layout.n_features + i)
            found[i] = None
        enc = None
        if ok:
            base = self._base.copy()
            base[present] = 0.0
            base.flags.writeable = False
            mag_a, ang_a, col_a, pos_a, rcol_a = (np.asarray(a, dtype=np.intp) for a in (
                mag, ang, col, raw_pos, raw_col))
            enc = _Encoding(mag_a, ang_a, col_a, col_a + 1, pos_a, rcol_a, base,
                            none_given=not present,
                            imputed=tuple(mid for i, mid in enumerate(self.layout.ids)
                                          if i not in found),
                            ignored=tuple(ignored))
        self._encodings[layout] = enc
        return enc

    def encode_batch(self, batch: Sequence[Sequence[Measurement]]) -> tuple[
            np.ndarray, list[list[str]], list[list[str]], dict[int, list[str]]]:
        """The network inputs of many snapshots (as ``InputLayout.encode``, stacked).

        Snapshots given as measurement blocks are encoded a layout at a time, from their
        rows of values; the others measurement by measurement. Both give the same inputs.

        Returns:
            (x of shape (snapshots, input_size) float32, imputed ids per snapshot,
            ignored ids per snapshot, problems of the snapshots the model cannot take:
            a value beyond float32, or none of the model's inputs given).
        """
        n_feat = self.layout.n_features
        imputed_all: list[list[str] | None] = [None] * len(batch)
        ignored_all: list[list[str]] = [[] for _ in batch]
        groups: dict[_Encoding, list[int]] = {}
        generic: list[int] = []
        for b, measurements in enumerate(batch):
            enc = (self._encoding(measurements.layout)
                   if isinstance(measurements, MeasurementBlock) else None)
            if enc is None:
                generic.append(b)
            else:
                groups.setdefault(enc, []).append(b)
        problems: dict[int, list[str]] = {}
        empty: list[int] = []  # rows with none of the model's inputs
        if len(groups) == 1 and not generic:  # the common case: one layout, filled in place
            (enc, rows), = groups.items()
            x = np.empty((len(batch), self.layout.size))
            x[:] = enc.base
            self._fill(enc, x, batch, rows)
        else:
            x = np.tile(self._base, (len(batch), 1))
            for enc, rows in groups.items():
                sub = np.empty((len(rows), self.layout.size))
                sub[:] = enc.base
                self._fill(enc, sub, batch, rows)
                x[rows] = sub
        for enc, rows in groups.items():
            imputed, ignored = list(enc.imputed), list(enc.ignored)
            for b in rows:
                imputed_all[b] = imputed.copy()
                ignored_all[b] = ignored.copy()
            if enc.none_given:
                empty += rows
        if generic:
            self._encode_each(batch, generic, x, ignored_all)
            ind = x[:, n_feat:]
            ids = self.layout.ids
            for b in generic:
                imputed_all[b] = [ids[j] for j in np.flatnonzero(ind[b])]
                if ind[b].all():
                    empty.append(b)
        if np.abs(x).max(initial=0.0) > _F32_MAX:
            for b, col in zip(*np.nonzero(np.abs(x) > _F32_MAX), strict=True):
                mid = self.layout.features[col][0] if col < n_feat else self.layout.ids[col]
                problems.setdefault(int(b), []).append(
                    f"measurement {mid!r}: a value is too large for the P2N2 model (beyond "
                    "float32)")
        for b in sorted(empty):
            problems.setdefault(b, []).append(
                "none of the P2N2 model's inputs is in the snapshot; it cannot estimate from "
                "defaults alone")
        if problems:
            x[list(problems)] = self._base  # refused rows: keep the cast below finite
        return x.astype(np.float32), imputed_all, ignored_all, problems  # type: ignore[return-value]

    @staticmethod
    def _fill(enc: _Encoding, x: np.ndarray, batch: Sequence[Sequence[Measurement]],
              rows: list[int]) -> None:
        """Write the values of ``batch[rows]`` (blocks of ``enc``'s layout) into ``x``."""
        vals = (batch[rows[0]].values[None, :] if len(rows) == 1  # type: ignore[attr-defined]
                else np.stack([batch[b].values for b in rows]))  # type: ignore[attr-defined]
        _p2n2_kernels.fill_rows(vals, x, enc.magnitude, enc.angle, enc.phasor_column,
                                enc.imag_column, enc.raw_position, enc.raw_column)

    def _encode_each(self, batch: Sequence[Sequence[Measurement]], rows: list[int],
                     x: np.ndarray, ignored_all: list[list[str]]) -> None:
        """Fill ``x``'s rows measurement by measurement (and each row's ignored ids)."""
        index = self._index
        bs: list[int] = []
        ins: list[int] = []
        vals: list[tuple[float, ...]] = []
        for b in rows:
            ignored = ignored_all[b]
            for meas in batch[b]:
                i = index.get(meas.id)
                if i is None:
                    if FEATURES[meas.kind]:
                        ignored.append(meas.id)
                    continue
                bs.append(b)
                ins.append(i)
                vals.append(meas.values)
        if ins:
            b_idx, i_idx = np.asarray(bs), np.asarray(ins)
            codes = self._kind_code[i_idx]
            for code in np.unique(codes):
                sel = np.flatnonzero(codes == code)
                kind = self._kinds[code]
                feats = channels_to_features(kind, np.asarray([vals[j] for j in sel], dtype=float))
                start = self._offset[i_idx[sel]]
                for k in range(feats.shape[1]):
                    x[b_idx[sel], start + k] = feats[:, k]
            x[b_idx, self.layout.n_features + i_idx] = 0.0

    def _run(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sess = self.batch_session if len(x) >= BATCH_SESSION_MIN_ROWS else self.session
        vm, va = sess.run(self.output_names, {self.input_name: x})
        return vm, va

    def estimate_many(self, batch: Sequence[Sequence[Measurement]]) -> list[
            Estimate | DsseError]:
        """Each snapshot's estimate, or why the model cannot give one; one inference.

        Errors are :class:`InvalidMeasurement` (see :meth:`encode_batch`) and
        :class:`ModelError` (the network gave a non-finite voltage).
        """
        prep = self._prepare(batch)
        if not prep.ok:
            return prep.out
        return self._finish(prep, *self._run(prep.x))

    async def estimate_many_async(self, batch: Sequence[Sequence[Measurement]]) -> list[
            Estimate | DsseError]:
        """:meth:`estimate_many` for the event loop.

        The inference is awaited from the model's :attr:`batcher`, stacked with those of
        concurrent requests.
        """
        prep = self._prepare(batch)
        if not prep.ok:
            return prep.out
        vm, va = await self.batcher.run(prep.x)
        return self._finish(prep, vm, va)

    def _prepare(self, batch: Sequence[Sequence[Measurement]]) -> _Prepared:
        t0 = time.perf_counter()
        if not batch:
            return _Prepared(t0, np.zeros((0, self.layout.size), np.float32), [], [], [], [],
                             False)
        if len(batch) == 1:
            one = self._prepare_one(batch[0], t0)
            if one is not None:
                return one
        x, imputed, ignored, problems = self.encode_batch(batch)
        out: list[Estimate | DsseError] = [InvalidMeasurement(problems[b]) if b in problems
                                           else ModelError("") for b in range(len(batch))]
        ok = [b for b in range(len(batch)) if b not in problems]
        x = x[ok] if problems else x
        return _Prepared(t0, x, ok, out, imputed, ignored,
                         _p2n2_kernels.leaves_range(x, self._hi_margin, self._lo_margin))

    def _prepare_one(self, measurements: Sequence[Measurement], t0: float) -> _Prepared | None:
        """One measurement block encoded as :meth:`encode_batch` would, or None.

        The service's common request, one snapshot of a layout seen before, without the
        batch's grouping: the same inputs, some 30 µs sooner (``dsse bench --only
        p2n2``). None where the batch path has something to say (no encoding, none of
        the model's inputs, a value beyond float32).
        """
        if not isinstance(measurements, MeasurementBlock):
            return None
        enc = self._encoding(measurements.layout)
        if enc is None or enc.none_given:
            return None
        x, fits, outside = _p2n2_kernels.encode_one(
            measurements.values, enc.base, enc.magnitude, enc.angle, enc.phasor_column,
            enc.imag_column, enc.raw_position, enc.raw_column, self._hi_margin,
            self._lo_margin)
        if not fits:
            return None
        return _Prepared(t0, x, [0], [ModelError("")], [list(enc.imputed)],
                         [list(enc.ignored)], outside)

    def _finish(self, prep: _Prepared, vm: np.ndarray, va: np.ndarray) -> list[
            Estimate | DsseError]:
        out = prep.out
        vm, va, finite = _p2n2_kernels.decode_rows(vm, va)
        sig_vm, sig_va, warnings = self._trust(prep)
        each_ms = (time.perf_counter() - prep.t0) * 1e3 / len(out)
        for row, b in enumerate(prep.ok):
            if not finite[row]:
                out[b] = ModelError("the P2N2 model gave non-finite voltages; the snapshot is "
                                    "far outside what it was trained on")
                continue
            out[b] = Estimate(feeder=self.feeder, v_pu=None, method="p2n2",  # type: ignore[arg-type]
                              model=dict(self.info), imputed=prep.imputed[b],
                              ignored=prep.ignored[b], elapsed_ms=each_ms, reason="P2N2",
                              polar=(vm[row], va[row]),
                              sigma_vm_pu=None if sig_vm is None else (
                                  sig_vm if sig_vm.ndim == 1 else sig_vm[row]),
                              sigma_va_deg=None if sig_va is None else (
                                  sig_va if sig_va.ndim == 1 else sig_va[row]),
                              warnings=warnings[row])
        return out

    def _trust(self, prep: _Prepared) -> tuple[np.ndarray | None, np.ndarray | None,
                                                list[list[dict[str, Any]]]]:
        """The sigmas of the prepared rows and their warnings (see the module docstring).

        The sigmas are ``(rows, nodes)``, or the calibrated ones ``(nodes,)`` (read-only)
        where they hold for every row.
        """
        cal = self.calibration
        n = len(prep.ok)
        if cal is None:
            return None, None, [[{"code": "uncalibrated", "message": "the P2N2 model has no "
                                  "calibration (re-export it or run 'dsse calibrate'): this "
                                  "answer has no standard deviations"}] for _ in range(n)]
        warnings: list[list[dict[str, Any]]] = [[] for _ in range(n)]
        outside = prep.outside
        if not outside and not any(prep.imputed[b] for b in prep.ok):
            return self._sigma_vm, self._sigma_va, warnings  # the common case: calibrated
        x = prep.x[:, :self.layout.n_features]
        counts = np.fromiter((len(prep.imputed[b]) for b in prep.ok), dtype=float, count=n)
        f_vm, f_va = cal.scale_for_missing(counts)
        widen = np.ones(n)
        shift_pu = np.zeros(n)
        if outside:
            x = x.astype(float)
            excess, out = cal.outside(x)
            if out.any():
                rows, cols = np.nonzero(out)
                feats = self.layout.features
                for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
                    mid, feat = feats[c]
                    e = float(excess[r, c])
                    lo, hi = float(cal.lo[c]), float(cal.hi[c])  # type: ignore[index]
                    item = {"code": "input_out_of_range", "input": mid, "feature": feat,
                            "value": float(x[r, c]), "range": [lo, hi],
                            "excess_sigmas": round(e, 3),
                            "message": f"input {mid!r} ({feat} = {x[r, c]:.6g}) lies {e:.1f} "
                                       f"training standard deviations outside the range "
                                       f"[{lo:.6g}, {hi:.6g}] the model was trained on"}
                    if cal.state is not None and cal.state[c]:
                        item["state"] = True
                        item["message"] = (f"state {mid!r} ({feat} = {x[r, c]:.6g}) was never "
                                           f"seen in training (range [{lo:.6g}, {hi:.6g}]): "
                                           "the network has not learned this configuration "
                                           "of the feeder")
                    warnings[r].append(item)
                    widen[r] = max(widen[r], 1.0 + e)
                    if cal.voltage[c]:  # type: ignore[index]
                        shift_pu[r] = max(shift_pu[r], e * float(cal.std[c]))  # type: ignore[index]
        sv = cal.sigma_vm_pu[None, :] * (f_vm * widen)[:, None]
        if shift_pu.any():
            sv = np.sqrt(sv ** 2 + (shift_pu ** 2)[:, None])
        sa = cal.sigma_va_deg[None, :] * (f_va * widen)[:, None]
        return sv, sa, warnings

    def estimate_batch(self, batch: Sequence[Sequence[Measurement]]) -> list[Estimate]:
        """Estimate many snapshots in one inference, each as :meth:`estimate` would.

        Raises:
            InvalidMeasurement: naming each snapshot (``snapshots[k]: ...``) the model
                cannot take.
            ModelError: the network gave a non-finite voltage.
        """
        outs = self.estimate_many(batch)
        problems: list[str] = []
        for k, o in enumerate(outs):
            if isinstance(o, InvalidMeasurement):
                problems += [f"snapshots[{k}]: {p}" for p in o.problems]
            elif isinstance(o, DsseError):
                raise o
        if problems:
            raise InvalidMeasurement(problems)
        return outs  # type: ignore[return-value]

    def estimate(self, measurements: Sequence[Measurement]) -> Estimate:
        """Estimate one snapshot (method ``p2n2``; observability unchecked).

        Raises:
            InvalidMeasurement: a value beyond float32, or none of the model's inputs given.
            ModelError: the network gave a non-finite voltage.
        """
        (out,) = self.estimate_many([measurements])
        if isinstance(out, DsseError):
            raise out
        return out


def _where(desc: tuple[str, str, str | None, str | None]) -> str:
    kind, bus, phase, element = desc
    if kind == "power":
        return f"a power measurement of load {element}"
    s = f"a {kind} at bus {bus}"
    if phase:
        s += f" phase {phase}"
    if element:
        s += f" on {element}"
    return s


def _read_manifest(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ModelError(f"no model manifest at {path}")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise ModelError(f"{path} does not hold a JSON object")
    return doc


def _check_inputs(feeder: Feeder, plan: MeasurementPlan | None,
                  inputs: list[Any]) -> list[str]:
    """Every manifest input must exist on the feeder and mean what the plan means by it."""
    problems: list[str] = []
    by_id = plan.by_id() if plan else {}
    seen: set[str] = set()
    for k, item in enumerate(inputs):
        if not isinstance(item, dict) or not isinstance(item.get("id"), str):
            problems.append(f"inputs[{k}] is not an object with an 'id'")
            continue
        mid, kind, bus = item["id"], item.get("type"), item.get("bus")
        where = f"input {mid!r}"
        if mid in seen:
            problems.append(f"{where}: duplicate id")
        seen.add(mid)
        if kind not in FEATURES or not FEATURES[kind]:
            problems.append(f"{where}: type {kind!r} gives no network input")
            continue
        feats, defaults = item.get("features"), item.get("defaults")
        if feats != list(FEATURES[kind]):
            problems.append(f"{where}: features {feats!r}, expected {list(FEATURES[kind])}")
        if not isinstance(defaults, list) or len(defaults) != len(FEATURES[kind]) or not all(
                isinstance(d, int | float) and np.isfinite(d) for d in defaults):
            problems.append(f"{where}: defaults must be {len(FEATURES[kind])} finite numbers")
        if bus not in feeder.bus_nodes:
            problems.append(f"{where}: bus {bus!r} is not a bus of feeder {feeder.name}")
        phase = item.get("phase")
        if kind in ("voltage_phasor", "current_phasor", "voltage_magnitude") and \
                f"{bus}.{phase}" not in feeder.node_index:
            problems.append(f"{where}: node {bus}.{phase} is not a node of feeder {feeder.name}")
        if kind == "power" and str(item.get("load")).lower() not in feeder.load_by_name:
            problems.append(f"{where}: load {item.get('load')!r} is not a load of {feeder.name}")
        if kind == "current_phasor":
            try:
                feeder.branch(str(item.get("element")))
            except KeyError:
                problems.append(f"{where}: element {item.get('element')!r} is not a branch of "
                                f"{feeder.name}")
        pm = by_id.get(mid)
        if plan is not None and pm is None:
            problems.append(f"{where}: not a measurement of scenario {plan.scenario.name!r} on "
                            f"{feeder.name}")
        elif pm is not None:
            element = item.get("load") if kind == "power" else item.get("element")
            if (pm.kind, pm.bus, pm.phase, pm.element) != (kind, bus, phase, element):
                problems.append(f"{where}: the scenario's {mid!r} is a {pm.kind} at "
                                f"{pm.bus} {pm.phase or ''} {pm.element or ''}".rstrip())
    return problems
