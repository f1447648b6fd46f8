"""``dsse estimate``: one snapshot file in, the estimate JSON out.

``--method wls`` runs the WLS estimator (:func:`grid.wls.estimate_wls`) from the flat
start; ``p2n2`` and ``auto`` go through the service's estimator policy
(``service.policy.estimate``) with the folder's P2N2 model when there is one. Where the
policy is not installed, ``auto`` is WLS and ``p2n2`` is refused.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from dsse.cli import app, emit, fail, friendly

METHODS = ("auto", "wls", "p2n2")


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Limit BLAS to one thread while estimating.

    The estimators' kernels are small; on a busy machine a multi-threaded BLAS makes
    them many times slower.
    """
    import scipy.linalg  # noqa: F401  (load the BLAS before limiting it)

    try:
        from threadpoolctl import threadpool_limits
    except ModuleNotFoundError:  # pragma: no cover
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def read_snapshot(path: Path) -> Any:
    """The decoded JSON of a snapshot file (``-`` reads standard input)."""
    import sys

    from grid.errors import InvalidMeasurement

    text = sys.stdin.read() if str(path) == "-" else path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidMeasurement([f"{path} is not valid JSON: {exc}"]) from exc


def _defaults(feeder: Any, body: Any) -> Any:
    """The plan whose sigmas fill in missing ones: the snapshot's scenario if it names one."""
    from grid.errors import InvalidScenario
    from grid.measurements import load_scenario, make_plan

    name = body.get("scenario") if isinstance(body, dict) else None
    if not isinstance(name, str):
        return None
    try:
        return make_plan(feeder, load_scenario(name))
    except InvalidScenario:
        return None


def _policy() -> Any | None:
    try:
        from service import policy
    except ModuleNotFoundError as exc:
        if exc.name not in ("service.policy", "service"):
            raise
        return None
    return policy


def _model(model_dir: Path, feeder: Any) -> Any | None:
    """The folder's P2N2 model (one per plan, as the service loads them), or None."""
    if not (model_dir / "manifest.json").is_file():
        return None
    from service.p2n2 import P2N2Model

    model = P2N2Model(model_dir, feeder)
    others = sorted(model_dir.glob("manifest.*.json"))
    if not others:
        return model
    from service.registry import PlanModels

    return PlanModels([model, *(P2N2Model(model_dir, feeder, manifest_path=p) for p in others)])


@app.command()
@friendly
def estimate(
    model_dir: Annotated[Path, typer.Argument(help="Folder holding feeder.json (and a model).")],
    snapshot: Annotated[Path, typer.Argument(help="Snapshot JSON file ('-': standard input).")],
    method: Annotated[str, typer.Option(help="Estimator: auto, wls or p2n2.")] = "auto",
) -> None:
    """Estimate every bus-phase voltage of one snapshot and print the estimate JSON."""
    from grid.errors import NotObservableError
    from grid.feeder import Feeder
    from grid.measurements import parse_snapshot
    from grid.wls import estimate_wls

    if method not in METHODS:
        fail(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    feeder = Feeder.load(model_dir)
    body = read_snapshot(snapshot)
    measurements = parse_snapshot(feeder, body, defaults=_defaults(feeder, body))
    policy = _policy() if method != "wls" else None
    if method == "p2n2" and policy is None:
        fail("method p2n2 is unavailable: the service's estimator (service.policy) is not "
             "installed; use --method wls")
    with one_blas_thread():
        if policy is not None:
            est = policy.estimate(feeder, _model(model_dir, feeder), measurements, method)
        else:
            try:
                est = estimate_wls(feeder, measurements)
            except NotObservableError as exc:
                fail(f"{exc}; WLS cannot estimate it (P2N2 can: --method p2n2)")
            est.observable = True
            est.reason = ("WLS (requested)" if method == "wls"
                          else "P2N2 is unavailable here; WLS answered")
            d = est.wls
            if d is not None and not d.chi2_passed:
                est.reason += (f"; the chi-square test failed (J = {d.objective:.4g} > "
                               f"{d.chi2_threshold:.4g}): the measurements may hold bad data")
    emit(est.to_json())
