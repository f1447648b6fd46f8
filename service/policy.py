"""Which estimator answers: P2N2, WLS, or both (``auto``).

``auto``: P2N2 always answers, fast. Where the snapshot makes the feeder observable, WLS
then runs from P2N2's estimate as its start, and its result is returned when it
converges and passes the chi-square test; otherwise P2N2's result is, with the reason
(not observable and which nodes, WLS did not converge, the chi-square test failed).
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
from collections.abc import Sequence
from typing import Literal, Protocol, get_args

import numpy as np

from grid.errors import ConvergenceError, DsseError, InvalidMeasurement, NotObservableError
from grid.estimate import Estimate
from grid.feeder import Feeder
from grid.measurements import Measurement

Method = Literal["auto", "p2n2", "wls"]
METHODS: tuple[str, ...] = get_args(Method)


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
    (out,) = _timed([out], t0)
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
        return _timed(fast, t0)
    # auto: WLS wherever the snapshot passed the model's checks, from P2N2's answer
    starts = [fast[k].v_pu if isinstance(fast[k], Estimate) else None for k in todo]
    wls_outs = _wls_many(feeder, [batch[k] for k in todo], starts)
    outs: list[Outcome] = list(fast)
    for k, w in zip(todo, wls_outs, strict=True):
        outs[k] = _choose(fast[k], w)
    return _timed(outs, t0)


def _choose(fast: Outcome, w: Outcome) -> Outcome:
    """The auto policy's choice between P2N2's answer and WLS's outcome."""
    if isinstance(fast, DsseError):
        # P2N2 could not answer (no input of the model given): WLS alone, or its error
        if isinstance(w, Estimate):
            w.observable = True
            w.reason = f"P2N2 cannot answer ({fast}); WLS answered" + _chi2_note(w)
        return w
    if isinstance(w, NotObservableError):
        fast.observable = False
        fast.reason = f"not observable: {_nodes(w.nodes)} cannot be estimated by WLS; P2N2 answered"
        return fast
    if isinstance(w, ConvergenceError):
        fast.observable = True
        fast.reason = f"WLS did not converge ({w}); P2N2 answered"
        return fast
    if isinstance(w, DsseError):  # WLS refused the snapshot for another reason
        fast.reason = f"{_WLS_CANNOT}({w}); P2N2 answered"
        return fast
    diag = w.wls
    if diag is not None and not diag.converged:
        fast.observable = True
        fast.wls = diag
        fast.reason = f"WLS did not converge in {diag.iterations} iterations; P2N2 answered"
        return fast
    if diag is not None and not diag.chi2_passed:
        fast.observable = True
        fast.wls = diag
        fast.reason = (f"WLS chi-square test failed (J = {diag.objective:.4g} > "
                       f"{diag.chi2_threshold:.4g}); P2N2 answered")
        return fast
    w.observable = True
    w.model = fast.model
    if not w.ignored:
        w.ignored = []
    iters = f" in {diag.iterations} iterations" if diag is not None else ""
    j = (f" (J = {diag.objective:.4g} <= {diag.chi2_threshold:.4g})" if diag is not None else "")
    w.reason = (f"observable: WLS from P2N2's estimate converged{iters} and passed the "
                f"chi-square test{j}")
    return w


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
