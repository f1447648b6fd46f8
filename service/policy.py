"""Which estimator answers: P2N2, WLS, or both (``auto``).

``auto``: P2N2 always answers first, fast, with its calibrated per-node sigmas. Where the
snapshot makes the feeder observable, WLS then runs from P2N2's estimate as its start.
The answer is the better of what is known, with the reason saying which and why:

- WLS converged and passed the chi-square test, P2N2's inputs inside its training range:
  both estimates combined node by node with the least-variance weights for correlated
  errors (P2N2's calibrated sigmas against WLS's covariance, correlation
  :data:`ERROR_CORRELATION`), ``method_used`` ``p2n2+wls``. The combination is never
  worse than the better of the two where their sigmas are right, and its sigma is the
  bound for fully correlated errors.
- some P2N2 input outside its training range (the network extrapolates): its sigmas are
  widened (:mod:`grid.calibration`); where WLS then weighs more (P2N2's median weight
  below one half), or failed its chi-square test, or the input is a discrete state the
  network never saw (a switch position: another network configuration, which WLS models
  through the state's admittance), WLS answers alone, carrying P2N2's
  ``input_out_of_range`` warnings (and ``wls_chi2_failed`` if so); else the combination
  does, with the warnings.
- the two disagree beyond their sigmas (:data:`DISAGREE_Z`): WLS answers, with an
  ``estimates_disagree`` warning.
- WLS's chi-square test failed: P2N2 answers, with a ``wls_chi2_failed`` warning.
- not observable, WLS did not converge or refused: P2N2 answers.

Without calibrated sigmas (an old model) WLS answers wherever it passes, as before.
On a feeder without a P2N2 model ``auto`` is WLS. Where P2N2 cannot answer a snapshot
(none of its inputs given) WLS answers alone from a flat start.

``p2n2``: the network only; measurements it does not know are refused.
``wls``: WLS only, from a flat start; an unobservable snapshot raises
:class:`~grid.errors.NotObservableError` naming the nodes.

Everything is batch-first: a single snapshot is a batch of one, so a batch answers
exactly what single calls answer.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import numpy as np

from grid.errors import ConvergenceError, DsseError, InvalidMeasurement, NotObservableError
from grid.estimate import Estimate
from grid.feeder import Feeder
from grid.measurements import Measurement
from service import _policy_kernels

Method = Literal["auto", "p2n2", "wls"]
METHODS: tuple[str, ...] = get_args(Method)
COMBINED = "p2n2+wls"
"""``method_used`` of an ``auto`` answer that combines both estimators."""


class MethodUnavailable(DsseError):
    """The method asked for cannot run on this feeder (no P2N2 model)."""


class BatchError(DsseError):
    """Some snapshots of a batch cannot be estimated.

    Attributes:
        errors: (snapshot index, its error) for each failing snapshot.
        label: what a snapshot is called in the messages: ``snapshots`` (``snapshots[3]``),
            or ``values`` for the rows of a columnar batch.
    """

    def __init__(self, errors: Sequence[tuple[int, DsseError]], size: int,
                 label: str = "snapshots") -> None:
        self.errors = list(errors)
        self.label = label
        k, first = self.errors[0]
        super().__init__(f"{len(self.errors)} of {size} snapshot(s) cannot be estimated; "
                         f"{label}[{k}]: {first}")

    def details(self) -> list[str]:
        """One line per problem, each naming its snapshot."""
        out: list[str] = []
        for k, exc in self.errors:
            lines = exc.problems if isinstance(exc, InvalidMeasurement) else [str(exc)]
            out += [f"{self.label}[{k}]: {line}" for line in lines]
        return out


class NeuralModel(Protocol):
    """What the policy needs of a neural estimator (:class:`service.p2n2.P2N2Model`)."""

    def check(self, measurements: Sequence[Measurement], allow_unknown: bool) -> None:
        """Raise InvalidMeasurement for measurements it must not be fed."""

    def estimate_many(self, batch: Sequence[Sequence[Measurement]]) -> list[
            Estimate | DsseError]:
        """Each snapshot's estimate, or why it cannot give one."""

    async def estimate_many_async(self, batch: Sequence[Sequence[Measurement]]) -> list[
            Estimate | DsseError]:
        """The same, awaited on the event loop."""


Outcome = Estimate | DsseError
_WLS_CANNOT = "WLS cannot estimate this snapshot "


def estimate(feeder: Feeder, model: NeuralModel | None, measurements: Sequence[Measurement],
             method: str = "auto") -> Estimate:
    """Estimate one snapshot with the method asked for (see the module docstring).

    Args:
        feeder: the feeder.
        model: its P2N2 model, or None where it has none.
        measurements: the snapshot, parsed.
        method: ``auto``, ``p2n2`` or ``wls``.

    Raises:
        MethodUnavailable: ``p2n2`` on a feeder without a model.
        InvalidMeasurement: measurements the chosen method cannot use.
        NotObservableError: ``wls`` (or ``auto`` without a model) on an unobservable snapshot.
        ConvergenceError: WLS was the only method and did not converge.
    """
    (out,) = estimate_outcomes(feeder, model, [measurements], method)
    if isinstance(out, DsseError):
        raise out
    return out


async def estimate_p2n2(feeder: Feeder, model: NeuralModel | None,
                        measurements: Sequence[Measurement]) -> Estimate:
    """``estimate(..., "p2n2")`` for the event loop: the same answer and errors.

    The inference is awaited (stacked with concurrent requests' where the model batches).

    Raises:
        MethodUnavailable: a feeder without a model.
        InvalidMeasurement: measurements the model cannot use.
        ModelError: the network gave a non-finite voltage.
    """
    if model is None:
        raise MethodUnavailable(f"feeder {feeder.name} has no P2N2 model; use method "
                                "auto or wls")
    t0 = time.perf_counter()
    model.check(measurements, allow_unknown=False)
    (out,) = await model.estimate_many_async([measurements])
    if isinstance(out, Estimate):
        out.reason = "P2N2 (requested)"
    (out,) = _named(_timed([out], t0))
    if isinstance(out, DsseError):
        raise out
    return out


async def estimate_auto(feeder: Feeder, model: NeuralModel, measurements: Sequence[Measurement],
                        wls: Callable[[np.ndarray | None], Awaitable[Estimate]]) -> Estimate:
    """``estimate(..., "auto")`` for the event loop, WLS run by ``wls``: the same answer.

    P2N2's inference is awaited from the model's batcher, stacked with concurrent
    requests' (P2N2's and ``auto``'s); ``wls(start)`` runs :func:`auto_wls` wherever the
    caller puts it (a worker process, a pool thread, a turn of the loop) from P2N2's
    estimate, or from a flat start (None) where P2N2 could not answer. Then the policy
    chooses, as :func:`estimate` does. ``elapsed_ms`` is the whole, waits included.

    Args:
        feeder: the feeder.
        model: its P2N2 model.
        measurements: the snapshot, parsed.
        wls: runs ``auto_wls(feeder, measurements, start)``; the errors it raises on
            purpose (a :class:`~grid.errors.DsseError`) are WLS's outcome, any other
            (a full queue) the request's.

    Raises:
        InvalidMeasurement: measurements the model cannot use.
        DsseError: neither estimator could answer.
    """
    t0 = time.perf_counter()
    model.check(measurements, allow_unknown=True)
    (fast,) = await model.estimate_many_async([measurements])
    w: Outcome
    try:
        w = await wls(fast.v_pu if isinstance(fast, Estimate) else None)
    except DsseError as exc:
        w = exc
    (out,) = _named(_timed([_choose(fast, w)], t0))
    if isinstance(out, DsseError):
        raise out
    return out


def auto_wls(feeder: Feeder, measurements: Sequence[Measurement],
             start: np.ndarray | None) -> Estimate:
    """``auto``'s WLS from P2N2's estimate ``start`` (None: a flat start), before the choice.

    Raises:
        DsseError: what WLS raises (not observable, no convergence, bad data it refuses).
    """
    (out,) = _wls_many(feeder, [measurements], [start])
    if isinstance(out, DsseError):
        raise out
    return out


def estimate_batch(feeder: Feeder, model: NeuralModel | None,
                   batch: Sequence[Sequence[Measurement]], method: str = "auto",
                   label: str = "snapshots") -> list[Estimate]:
    """Estimate many snapshots: P2N2 in one inference, WLS through its batch path.

    Args:
        feeder: the feeder.
        model: its P2N2 model, or None where it has none.
        batch: the snapshots, parsed.
        method: ``auto``, ``p2n2`` or ``wls``.
        label: what the errors call a snapshot (see :class:`BatchError`).

    Raises:
        MethodUnavailable: ``p2n2`` on a feeder without a model.
        BatchError: naming every snapshot that cannot be estimated and why.
    """
    outs = estimate_outcomes(feeder, model, batch, method)
    errors = [(k, o) for k, o in enumerate(outs) if isinstance(o, DsseError)]
    if errors:
        raise BatchError(errors, len(outs), label)
    return outs  # type: ignore[return-value]


def estimate_outcomes(feeder: Feeder, model: NeuralModel | None,
                      batch: Sequence[Sequence[Measurement]],
                      method: str = "auto") -> list[Outcome]:
    """Each snapshot's estimate, or the error that stops it, in order.

    Raises:
        ValueError: an unknown method.
        MethodUnavailable: ``p2n2`` on a feeder without a model.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    t0 = time.perf_counter()
    if method == "wls":
        outs = _timed(_wls_many(feeder, batch, [None] * len(batch)), t0)
        for o in outs:
            if isinstance(o, Estimate):
                o.observable = True
                o.reason = "WLS (requested)" + _chi2_note(o)
                _warn_chi2(o)
        return outs
    if model is None:
        if method == "p2n2":
            raise MethodUnavailable(f"feeder {feeder.name} has no P2N2 model; use method "
                                    "auto or wls")
        outs = _timed(_wls_many(feeder, batch, [None] * len(batch)), t0)
        for o in outs:
            if isinstance(o, Estimate):
                o.observable = True
                o.reason = "no P2N2 model for this feeder; WLS answered" + _chi2_note(o)
                _warn_chi2(o)
        return outs
    checked: list[Outcome | None] = []
    for ms in batch:
        try:
            model.check(ms, allow_unknown=method == "auto")
            checked.append(None)
        except InvalidMeasurement as exc:
            checked.append(exc)
    todo = [k for k, c in enumerate(checked) if c is None]
    fast_outs = model.estimate_many([batch[k] for k in todo]) if todo else []
    fast: list[Outcome] = list(checked)  # type: ignore[arg-type]
    for k, o in zip(todo, fast_outs, strict=True):
        fast[k] = o
    if method == "p2n2":
        for o in fast:
            if isinstance(o, Estimate):
                o.reason = "P2N2 (requested)"
        return _named(_timed(fast, t0))
    # auto: WLS wherever the snapshot passed the model's checks, from P2N2's answer
    starts = [fast[k].v_pu if isinstance(fast[k], Estimate) else None for k in todo]
    wls_outs = _wls_many(feeder, [batch[k] for k in todo], starts)
    outs: list[Outcome] = list(fast)
    for k, w in zip(todo, wls_outs, strict=True):
        outs[k] = _choose(fast[k], w)
    return _named(_timed(outs, t0))


def _named(outs: list[Outcome]) -> list[Outcome]:
    """Where a feeder has a model per plan, each reason names the one that answered."""
    for o in outs:
        if isinstance(o, Estimate) and o.model and o.model.get("choice"):
            o.reason += f"; P2N2 {o.model['choice']}"
    return outs


def _choose(fast: Outcome, w: Outcome) -> Outcome:
    """The auto policy's answer from P2N2's answer and WLS's outcome (module docstring)."""
    if isinstance(fast, DsseError):
        # P2N2 could not answer (no input of the model given): WLS alone, or its error
        if isinstance(w, Estimate):
            w.observable = True
            w.reason = f"P2N2 cannot answer ({fast}); WLS answered" + _chi2_note(w)
            _warn_chi2(w)
        return w
    out_of_range = [x for x in fast.warnings if x.get("code") == "input_out_of_range"]
    range_note = (f"; {len(out_of_range)} input(s) outside the model's training range, its "
                  "sigmas widened" if out_of_range else "")
    states = [x["input"] for x in out_of_range if x.get("state")]
    if states:
        range_note += (f" (state(s) never seen in training: {', '.join(states)}; the network "
                       "has not learned this configuration)")
    if isinstance(w, NotObservableError):
        fast.observable = False
        fast.reason = (f"not observable: {_nodes(w.nodes)} cannot be estimated by WLS; P2N2 "
                       f"answered{range_note}")
        return fast
    if isinstance(w, ConvergenceError):
        fast.observable = True
        fast.reason = f"WLS did not converge ({w}); P2N2 answered{range_note}"
        return fast
    if isinstance(w, DsseError):  # WLS refused the snapshot for another reason
        fast.reason = f"{_WLS_CANNOT}({w}); P2N2 answered{range_note}"
        return fast
    diag = w.wls
    if diag is not None and not diag.converged:
        fast.observable = True
        fast.wls = diag
        fast.reason = (f"WLS did not converge in {diag.iterations} iterations; P2N2 "
                       f"answered{range_note}")
        return fast
    chi2_failed = diag is not None and not diag.chi2_passed
    w.observable = True
    w.model = fast.model
    if not w.ignored:
        w.ignored = []
    iters = f" in {diag.iterations} iterations" if diag is not None else ""
    have_sigmas = not (fast.sigma_vm_pu is None or fast.sigma_va_deg is None
                       or w.sigma_vm_pu is None or w.sigma_va_deg is None)
    agree = _agreement(fast, w) if have_sigmas else None
    if out_of_range and (chi2_failed or agree is None or bool(states) or agree.share < 0.5):
        # the network extrapolates: WLS, which needs no training range, carries the answer
        w.warnings = list(fast.warnings) + w.warnings
        _warn_chi2(w)
        first = out_of_range[0]
        w.reason = (f"{len(out_of_range)} input(s) outside P2N2's training range (first "
                    f"{first['input']}, {first['excess_sigmas']:.1f} training standard "
                    f"deviations out): WLS answered (converged{iters})" + _chi2_note(w))
        if states:
            w.reason = (f"state(s) never seen in P2N2's training ({', '.join(states)}): the "
                        f"network has not learned this configuration; WLS answered at the "
                        f"reported state (converged{iters})" + _chi2_note(w))
        return w
    if chi2_failed:
        fast.observable = True
        fast.wls = diag
        _warn_chi2(fast)
        fast.reason = (f"WLS chi-square test failed (J = {diag.objective:.4g} > "  # type: ignore[union-attr]
                       f"{diag.chi2_threshold:.4g}); P2N2 answered")  # type: ignore[union-attr]
        return fast
    j = (f" (J = {diag.objective:.4g} <= {diag.chi2_threshold:.4g})" if diag is not None else "")
    passed = f"WLS from P2N2's estimate converged{iters} and passed the chi-square test{j}"
    if not have_sigmas:
        lacking = ("P2N2 has no calibrated sigmas" if fast.sigma_vm_pu is None
                   or fast.sigma_va_deg is None else "WLS gives no node sigmas for it")
        w.reason = f"observable: {passed}; {lacking}, WLS answered"
        return w
    assert agree is not None
    z = agree.z
    if z > DISAGREE_Z:
        # one of them is wrong; WLS's measurements passed their test, the network is suspect
        w.warnings = list(fast.warnings) + w.warnings
        w.warn("estimates_disagree", f"P2N2 and WLS disagree by {z:.1f} combined standard "
               "deviations (median over nodes): P2N2 may be extrapolating",
               median_z=round(z, 3))
        w.reason = (f"observable: {passed}; P2N2 disagrees with it by {z:.1f} combined sigmas "
                    "(median over nodes): WLS answered")
        return w
    return _combined(fast, w, passed + range_note, agree)


DISAGREE_Z = 4.0
"""``auto`` answers with WLS alone, warning ``estimates_disagree``, where the median over
nodes of ``|vm_p2n2 - vm_wls| / sqrt(σ_p2n2² + σ_wls²)`` exceeds this: the two cannot both
be right. WLS's error is mostly common to every node, so the median is about one normal
draw; beyond 4 in 1 of 16,000 snapshots that are fine."""


ERROR_CORRELATION = 0.5
"""Correlation ``auto`` assumes between P2N2's and WLS's errors at a node. Both read the
same PMU magnitudes, which set the feeder's voltage level, so their errors share that
noise. Assuming them independent (plain inverse variance) was measured to cost accuracy:
on the IEEE 123 field feeder (``--quick`` study, scenario 1) WLS's sigmas were about 2.4
times P2N2's, it took 14 % of the weight, and on single snapshots the combination came out
up to 2x worse than P2N2 alone; on IEEE 13 (field conditions) ``auto`` was 1.16 x P2N2's
nu. With the correlation, WLS gets weight only where its sigma is below ``1 / ρ`` (twice)
P2N2's."""


@dataclass(frozen=True)
class _Agreement:
    """P2N2's and WLS's answers node by node (:func:`service._policy_kernels.agreement`).

    A WLS sigma of zero from noisy measurements is not a certainty but a missing figure;
    inverse-variance weighting would hand such a node to WLS alone. Where a WLS sigma is
    not finite and positive the node keeps P2N2's answer (and its sigma), and it takes no
    part in the medians.

    Attributes:
        z: the median over nodes of the magnitude difference in combined standard
            deviations (0 where no node has WLS sigmas).
        share: the median over nodes of P2N2's least-variance weight of the magnitudes
            against WLS (1 where no node has WLS sigmas).
        missing: nodes without a WLS sigma.
        combined: (4, nodes): the magnitudes and angles combined node by node by least
            variance for errors correlated ``ERROR_CORRELATION``, and their standard
            deviations (:func:`grid.calibration.inverse_variance`; angles combined
            relative to WLS's, so that they do not wrap).
    """

    z: float
    share: float
    missing: int
    combined: np.ndarray


def _agreement(fast: Estimate, w: Estimate) -> _Agreement:
    """The :class:`_Agreement` of two answers that both have sigmas."""
    cols = [np.ascontiguousarray(x, dtype=np.float64) for x in (
        fast.vm_pu, fast.va_deg, fast.sigma_vm_pu, fast.sigma_va_deg,
        w.vm_pu, w.va_deg, w.sigma_vm_pu, w.sigma_va_deg)]
    out = np.empty((4, cols[0].shape[0]))
    z, share, missing = _policy_kernels.agreement(*cols, ERROR_CORRELATION, out)
    return _Agreement(z, share, missing, out)


def _combined(fast: Estimate, w: Estimate, passed: str, agree: _Agreement) -> Estimate:
    """P2N2's and WLS's answers combined node by node (least variance, correlated errors)."""
    vm, va, sv, sa = agree.combined
    return Estimate(
        feeder=w.feeder, v_pu=None, method=COMBINED, sigma_vm_pu=sv, sigma_va_deg=sa,  # type: ignore[arg-type]
        observable=True, wls=w.wls, model=fast.model, imputed=fast.imputed,
        ignored=fast.ignored, warnings=list(fast.warnings) + list(w.warnings),
        polar=(vm, va),
        reason=(f"observable: {passed}; P2N2 and WLS combined node by node by least "
                f"variance (P2N2's weight: median {agree.share:.3f}, its calibrated sigmas "
                f"against WLS's covariance, errors correlated {ERROR_CORRELATION:g})"
                + ("" if not agree.missing else
                   f"; {agree.missing} node(s) without a WLS sigma keep P2N2's answer")))


def _warn_chi2(est: Estimate) -> None:
    """A ``wls_chi2_failed`` warning where WLS ran and failed its test."""
    d = est.wls
    if d is not None and d.converged and not d.chi2_passed and not any(
            x.get("code") == "wls_chi2_failed" for x in est.warnings):
        est.warn("wls_chi2_failed", f"WLS's chi-square test failed (J = {d.objective:.4g} > "
                 f"{d.chi2_threshold:.4g}): the measurements may hold bad data",
                 objective=float(d.objective), threshold=float(d.chi2_threshold))


def fallback_kind(est: Estimate) -> str | None:
    """Why ``auto`` answered with P2N2 rather than WLS, as a metric label (None: it did not)."""
    if est.method != "p2n2":
        return None
    if est.reason.startswith(_WLS_CANNOT):
        return "wls_error"
    if est.observable is None:
        return None
    if est.observable is False:
        return "not_observable"
    if est.wls is not None and est.wls.converged and not est.wls.chi2_passed:
        return "chi2_failed"
    return "not_converged"


def _chi2_note(est: Estimate) -> str:
    d = est.wls
    if d is not None and d.converged and not d.chi2_passed:
        return (f"; the chi-square test failed (J = {d.objective:.4g} > {d.chi2_threshold:.4g}): "
                "the measurements may hold bad data")
    return ""


def _nodes(nodes: Sequence[str]) -> str:
    shown = ", ".join(nodes[:8]) + (", …" if len(nodes) > 8 else "")
    return f"{len(nodes)} node(s) ({shown})"


def _timed(outs: list[Outcome], t0: float) -> list[Outcome]:
    """Each estimate's elapsed time (its share of the whole call); never a non-finite answer."""
    ms = (time.perf_counter() - t0) * 1e3 / max(len(outs), 1)
    for k, o in enumerate(outs):
        if isinstance(o, Estimate):
            # the network's estimates (polar) were checked where they were made
            if o.polar is None and not np.isfinite(o.v_pu).all():
                outs[k] = DsseError(f"{o.method} gave non-finite voltages for this snapshot")
                continue
            o.elapsed_ms = ms
    return outs


# --- WLS -------------------------------------------------------------------------------------


def _wls_many(feeder: Feeder, batch: Sequence[Sequence[Measurement]],
              starts: Sequence[np.ndarray | None]) -> list[Outcome]:
    """WLS on each snapshot; the errors it raises on purpose become outcomes.

    ``estimate_wls`` keeps one :class:`grid.wls.WlsEstimator` per measurement layout, so
    the snapshots of a batch (one layout, as a SCADA system sends them) share its
    structure and only their numbers are recomputed.
    """
    from grid.wls import estimate_wls

    outs: list[Outcome] = []
    for ms, start in zip(batch, starts, strict=True):
        try:
            outs.append(estimate_wls(feeder, ms, start=start))
        except DsseError as exc:
            outs.append(exc)
    return outs
