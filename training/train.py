"""Training PAWNN and P2N2: the functions evaluation and the CLI call.

:func:`train` takes a :class:`~training.dataset.Dataset` and a :class:`TrainConfig` and
returns a :class:`TrainResult` (the trained model in eval mode, its split, history and
held-out metrics). The loop:

1. split the truth rows (random 90/10 as the paper, chronological, or all);
2. fit the input normalization on noisy training inputs; the means are the defaults a
   missing measurement takes;
3. start the model's linear path at its masked least-squares fit on a few noise draws of
   the complete training snapshots (the hidden readouts start at zero, so the fresh
   model *is* that linear estimator); by default the linear path then stays fixed;
4. train the hidden network with Adam on the mean squared error of the normalized outputs
   (one scale for all magnitudes, one for all angles, so the magnitude term is
   proportional to nu), drawing fresh measurement noise every epoch and dropping a
   share of the load meters, so it learns what the linear map cannot: the correction
   when meters are missing, and any nonlinearity;
5. stop early on the validation nu (validation snapshots miss meters as the training
   ones do) and keep the best epoch.

Why the linear path: in these scenarios the map from measurements to voltages is close
to linear and its error is set by the measurement noise. A linear least-squares map
reaches nu of about 2.5e-6 p.u.^2 on IEEE 123, a dense two-layer MLP trained on top of it
does not improve on it, and the masked networks alone (no linear path) reach about 8e-5
within the CPU budget.

Every random choice is seeded (split, noise ``[seed, stream, epoch]``, torch).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from grid.topology import P2N2_DESIGN, Construction, Topology, layout_input_buses
from training.baselines import solve_ridge
from training.dataset import (
    STREAM_TEST,
    STREAM_TRAIN,
    STREAM_VAL,
    Dataset,
    Missing,
    Split,
)
from training.models import ModelConfig, Normalization, PhysicsAwareNet, output_scales
from training.simulate import Truth

SCHEDULES = ("onecycle", "cosine", "constant")
_FULL_SVD_MAX = 20_000_000
"""Largest fitted matrix of the bridge's fit decomposed in full (IEEE 123's is 4 M)."""


@dataclass(frozen=True)
class TrainConfig:
    """How a model is trained.

    Attributes:
        model: architecture choices.
        epochs: upper bound of epochs.
        batch_size: snapshots per step.
        lr: peak learning rate of Adam.
        schedule: ``onecycle``, ``cosine`` (to ``lr / 100``) or ``constant``.
        weight_decay: decoupled weight decay (AdamW) on the weights.
        patience: epochs without a better validation nu before stopping.
        fresh_noise: draw new measurement noise every epoch.
        missing: load meters dropped from training snapshots.
        va_weight: weight of the angle term of the loss.
        skip_alpha: ridge penalty of the least-squares start of the linear path.
        skip_lr_scale: learning rate of the linear path relative to ``lr`` (0 freezes it).
        skip_draws: noise draws of the training rows the least-squares start sees.
        skip_missing: the least-squares start sees the training's missing meters too.
        seed: seed of split, noise and weights.
        split: ``random``, ``chronological`` or ``all``.
        val_fraction: share of the training rows used for validation.
        train_rows: use at most this many training rows (quick runs).
        threads: torch intra-op threads. One by default: the networks' matrices are small,
            and on a shared two-core machine a second thread fights other processes
            (seven times slower when the machine was busy, in our measurements).
        max_seconds: stop after this much training time (the best epoch is kept).
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 40
    batch_size: int = 256
    lr: float = 2e-3
    schedule: str = "onecycle"
    weight_decay: float = 0.0
    patience: int = 8
    fresh_noise: bool = True
    missing: Missing = field(default_factory=lambda: Missing(share=0.5, max_count=10))
    va_weight: float = 1.0
    skip_alpha: float = 1e-3
    skip_lr_scale: float = 0.1
    skip_draws: int = 1
    skip_missing: bool = False
    seed: int = 0
    split: str = "random"
    val_fraction: float = 0.1
    train_rows: int | None = None
    threads: int = 1
    max_seconds: float | None = 200.0

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}; expected one of "
                             f"{', '.join(SCHEDULES)}")

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        d = asdict(self)
        d["model"] = self.model.to_json()
        return d


def default_config(arch: str = "p2n2", **overrides: Any) -> TrainConfig:
    """The configuration ``dsse train`` uses (chosen in the experiments of the report)."""
    design = P2N2_DESIGN if arch == "p2n2" else {"width": P2N2_DESIGN["width"]}
    model = ModelConfig(arch=arch, activation="tanh", residual=True, anchor=True,
                        **{"skip": "field", **design})
    cfg = TrainConfig(model=model, epochs=30, batch_size=256, lr=2e-3, schedule="onecycle",
                      patience=10, skip_draws=3, skip_lr_scale=0.0,
                      missing=Missing(share=0.3, max_count=10))
    return replace(cfg, **overrides)


QUICK = {"epochs": 3, "train_rows": 3000, "patience": 3, "max_seconds": 60.0}
"""Overrides of a ``--quick`` run: a few epochs on a few thousand snapshots."""


@dataclass
class TrainResult:
    """A trained model and what is known about it.

    Attributes:
        model: the network (eval mode, best validation epoch).
        dataset: the dataset it was trained on (normalization fitted).
        split: the rows of train, validation and test.
        config: the training configuration.
        history: per epoch: train loss, validation nu, seconds.
        metrics: test metrics (:func:`metrics`); validation metrics when no test rows.
        seconds: training time.
        best_epoch: the epoch kept.
    """

    model: PhysicsAwareNet
    dataset: Dataset
    split: Split
    config: TrainConfig
    history: list[dict[str, float]]
    metrics: dict[str, float]
    seconds: float
    best_epoch: int


def metrics(vm_hat: np.ndarray, vm_true: np.ndarray, va_hat: np.ndarray | None = None,
            va_true: np.ndarray | None = None) -> dict[str, float]:
    """The accuracy figures of estimates against the truth.

    ``nu`` is the paper's figure: the mean over snapshots of the sum over nodes of the
    squared magnitude error (p.u.^2). Angle errors are wrapped to [-180, 180).
    """
    e = np.asarray(vm_hat, dtype=np.float64) - np.asarray(vm_true, dtype=np.float64)
    out = {
        "nu": float((e**2).sum(axis=1).mean()),
        "mae_pu": float(np.abs(e).mean()),
        "rmse_pu": float(np.sqrt((e**2).mean())),
        "max_pu": float(np.abs(e).max()),
        "snapshots": int(e.shape[0]),
    }
    if va_hat is not None and va_true is not None:
        da = (np.asarray(va_hat, dtype=np.float64) - va_true + 180.0) % 360.0 - 180.0
        out["va_mae_deg"] = float(np.abs(da).mean())
        out["va_max_deg"] = float(np.abs(da).max())
    return out


def model_construction(ds: Dataset, config: ModelConfig) -> Construction:
    """The graph a network of ``config`` is built on for a dataset's feeder and PMUs."""
    return Construction.from_feeder(ds.feeder, ds.plan.scenario.pmu_buses, config.depth_rule,
                                    config.reduce, config.max_layers)


def build_model(ds: Dataset, config: ModelConfig, norm: Normalization | None = None,
                topo: Topology | Construction | None = None) -> PhysicsAwareNet:
    """A fresh network for a dataset's feeder and layout (normalization from ``norm``).

    ``topo``: a topology used as it is, a construction, or None (the construction
    ``config`` asks for, :func:`model_construction`).
    """
    cons = (model_construction(ds, config) if topo is None
            else topo if isinstance(topo, Construction) else Construction.of_topology(topo))
    im = cons.input_mask(layout_input_buses(ds.feeder, ds.plan, ds.layout))
    if norm is None:
        n = ds.feeder.n_nodes
        norm = Normalization(np.zeros(ds.layout.size), np.ones(ds.layout.size),
                             np.zeros(2 * n), np.ones(2 * n))
    return PhysicsAwareNet(cons, im, config, norm)


@torch.no_grad()
def predict(model: PhysicsAwareNet, x: np.ndarray, batch: int = 4096,
            normalized: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(vm_pu, va_deg) of raw input vectors (or normalized ones)."""
    model.eval()
    vm, va = [], []
    n = model.n_nodes
    for a in range(0, x.shape[0], batch):
        xb = torch.as_tensor(np.asarray(x[a:a + batch], dtype=np.float32))
        if normalized:
            y = model.forward_normalized(xb) * model.out_std + model.out_mean
            vm.append(y[:, :n].numpy())
            va.append(y[:, n:].numpy())
        else:
            p, q = model(xb)
            vm.append(p.numpy())
            va.append(q.numpy())
    return np.concatenate(vm), np.concatenate(va)


def init_linear_path(model: PhysicsAwareNet, xn: np.ndarray, yn: np.ndarray,
                     alpha: float) -> None:
    """Start the linear path at its masked least-squares fit of the normalized targets.

    The hidden network's readouts start at zero, so the fresh model *is* this linear
    estimator. With P2N2's boundary readout the fit has two stages: the outputs of the
    PMU-bus nodes from their inputs, then every other output from its own inputs and
    those fitted PMU-bus outputs. On a reduced construction the path reaches the core's
    nodes (``yn`` may hold every node; its core columns are used).
    """
    if model.skip is None:
        return
    if yn.shape[1] != 2 * model.n_core:
        yn = yn[:, model.core_cols.numpy()]
    mask = model.skip.mask.numpy() > 0
    w = solve_ridge(xn, yn, alpha, mask=None if mask.all() else mask)
    weight = w[:-1].T.copy()
    intercept = w[-1].copy()
    if model.anchor is not None:
        cols = model.anchor_cols.numpy()
        y_src = xn @ w[:-1, cols] + w[-1, cols]
        am = model.anchor.mask.numpy() > 0
        rows = np.flatnonzero(am.any(axis=1))
        x_aug = np.concatenate([xn, y_src], axis=1)
        m_aug = np.concatenate([mask[rows], am[rows]], axis=1)
        w2 = solve_ridge(x_aug, yn[:, rows], alpha, mask=m_aug)
        weight[rows] = w2[: xn.shape[1]].T
        intercept[rows] = w2[-1]
        a_w = np.zeros(am.shape)
        a_w[rows] = w2[xn.shape[1]:-1].T
        with torch.no_grad():
            model.anchor.weight.copy_(torch.as_tensor(a_w, dtype=torch.float32)
                                      * model.anchor.mask)
    if model.bridge_in is not None and model.bridge_out is not None:
        intercept += _fit_bridge(model, xn, yn, weight, intercept, alpha)
    with torch.no_grad():
        model.skip.weight.copy_(torch.as_tensor(weight, dtype=torch.float32) * model.skip.mask)
        # the readout biases of each node take the intercept
        inter = torch.as_tensor(intercept, dtype=torch.float32)
        n = model.n_core
        for nodes, lin in zip(model.readout_nodes, model.readout, strict=True):
            idx = torch.as_tensor(nodes, dtype=torch.long)
            lin.bias.copy_(torch.cat([inter[idx], inter[n + idx]]))  # type: ignore[union-attr]


def init_through_readout(model: PhysicsAwareNet, yn: np.ndarray, alpha: float) -> None:
    """Fit the through readout of eliminated nodes on the (normalized) truth.

    The outputs of an eliminated node follow from those of the kept buses it was
    eliminated onto (Kron reduction: a fixed linear map of their phasors, near-linear in
    magnitude and angle): masked least squares of its true outputs on theirs.

    Args:
        model: the network (nothing happens without eliminated nodes).
        yn: (rows, 2 * nodes) normalized true outputs of every node.
        alpha: ridge penalty.
    """
    if model.through is None:
        return
    n = model.n_nodes
    elim = model.construction.eliminated_nodes
    src = model.core_cols.numpy()[model.through_cols.numpy()]
    tgt = np.concatenate([elim, n + elim])
    mask = model.through.mask.numpy() > 0
    w = solve_ridge(yn[:, src], yn[:, tgt], alpha, mask=mask)
    with torch.no_grad():
        model.through.weight.copy_(torch.as_tensor(w[:-1].T, dtype=torch.float32)
                                   * model.through.mask)
        model.through.bias.copy_(torch.as_tensor(w[-1], dtype=torch.float32))  # type: ignore[union-attr]


def _fit_bridge(model: PhysicsAwareNet, xn: np.ndarray, yn: np.ndarray, weight: np.ndarray,
                intercept: np.ndarray, alpha: float) -> np.ndarray:
    """Set the bridge to the best low-rank map of what the masked linear path misses.

    Reduced-rank regression of the residual of the masked fit (boundary readout
    included) on every input: the full least-squares map projected on the leading
    directions of its fitted values.

    Returns:
        the shift the bridge's map needs added to the intercept.
    """
    assert model.bridge_in is not None and model.bridge_out is not None
    pred = xn @ weight.T + intercept
    if model.anchor is not None:
        cols = model.anchor_cols.numpy()
        a_w = (model.anchor.weight * model.anchor.mask).detach().numpy().astype(np.float64)
        pred = pred + pred[:, cols] @ a_w.T
    resid = yn - pred
    w = solve_ridge(xn, resid, alpha)
    xm = xn.mean(axis=0)
    fitted = (xn - xm) @ w[:-1]
    rank = model.bridge_in.out_features
    v = leading_directions(fitted, rank)  # (outputs, rank)
    with torch.no_grad():
        model.bridge_in.weight.copy_(torch.as_tensor((w[:-1] @ v).T, dtype=torch.float32))
        model.bridge_out.weight.copy_(torch.as_tensor(v, dtype=torch.float32))
    return resid.mean(axis=0) - xm @ w[:-1] @ v @ v.T


def leading_directions(a: np.ndarray, rank: int, full_max: int | None = None) -> np.ndarray:
    """(columns, rank): the leading right singular vectors of ``a``, largest first.

    A full SVD up to ``full_max`` elements (:data:`_FULL_SVD_MAX`), so IEEE 123's fit
    stays what it was; beyond, ARPACK's leading ``rank`` only (from a fixed start).
    """
    full_max = _FULL_SVD_MAX if full_max is None else full_max
    if a.size <= full_max or rank >= min(a.shape) - 1:
        _, _, vt = np.linalg.svd(a, full_matrices=False)
        return vt[:rank].T
    from scipy.sparse.linalg import svds

    v0 = np.random.default_rng(0).standard_normal(min(a.shape))
    _, sv, vt = svds(a, k=rank, v0=v0)
    return vt[np.argsort(sv)[::-1]].T


def held_out_inputs(ds: Dataset, rows: np.ndarray, seed: int, missing: Missing | None = None,
                ) -> np.ndarray:
    """The fixed raw test inputs of some rows (same for every method of a run).

    The noise does not depend on ``missing``; with it, the meters dropped for a larger
    count include those dropped for a smaller one.
    """
    return ds.inputs(rows, seed=seed, stream=STREAM_TEST, epoch=0, missing=missing)


held_out_inputs.__test__ = False  # type: ignore[attr-defined]  # not a pytest test
test_inputs = held_out_inputs
"""Alias of :func:`held_out_inputs`."""


def train(ds: Dataset, config: TrainConfig, progress: bool = False,
          split: Split | None = None, desc: str | None = None) -> TrainResult:
    """Train a network on a dataset.

    The normalization is fitted on ``ds`` itself (so baselines fitted afterwards on the
    same dataset see the same normalized inputs); the result holds a copy that keeps it.

    Args:
        ds: the dataset (its normalization is fitted here).
        config: the training configuration.
        progress: show a tqdm bar over epochs.
        split: rows to use; made from ``config.split`` and ``config.seed`` when None.
        desc: label of the progress bar.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    torch.set_num_threads(max(1, config.threads))
    torch.manual_seed(config.seed)
    split = split or ds.split(config.split, config.seed, config.val_fraction)
    train_rows = split.train
    if config.train_rows is not None and train_rows.size > config.train_rows:
        pick = np.random.default_rng([config.seed, 5]).choice(train_rows.size,
                                                              config.train_rows, replace=False)
        train_rows = np.sort(train_rows[pick])
    ds.fit_normalization(train_rows, seed=config.seed)
    # the result keeps this normalization even if the caller refits ``ds`` later
    ds = replace(ds)
    vm_tr, va_tr = ds.targets(train_rows)
    out_mean, out_std = output_scales(vm_tr, va_tr)
    norm = Normalization(ds.feature_mean, ds.feature_std, out_mean, out_std)
    model = build_model(ds, config.model, norm)
    y_tr = ((np.concatenate([vm_tr, va_tr], axis=1) - out_mean) / out_std).astype(np.float32)

    def draw(epoch: int) -> np.ndarray:
        return ds.inputs(train_rows, seed=config.seed, stream=STREAM_TRAIN, epoch=epoch,
                         missing=config.missing, normalized=True)

    x_tr = draw(0)
    draws = [x_tr if config.skip_missing else
             ds.inputs(train_rows, seed=config.seed, stream=STREAM_TRAIN, epoch=0,
                       normalized=True)]
    for j in range(1, config.skip_draws):
        draws.append(ds.inputs(train_rows, seed=config.seed, stream=STREAM_TRAIN,
                               epoch=100_000 + j, missing=config.missing if config.skip_missing
                               else None, normalized=True))
    # BLAS on the run's threads: the fit (and so the network) is then the same to the bit
    # whatever threads the process had been given (a worker, a server, a test session)
    with threadpool_limits(limits=max(1, config.threads), user_api="blas"):
        init_linear_path(model, np.concatenate(draws), np.tile(y_tr, (len(draws), 1)),
                         config.skip_alpha)
        init_through_readout(model, y_tr, config.skip_alpha)
    del draws
    val_rows = split.val
    # validation snapshots miss meters like the training ones, so early stopping weighs both
    x_val = ds.inputs(val_rows, seed=config.seed, stream=STREAM_VAL, missing=config.missing,
                      normalized=True)
    vm_val, _ = ds.targets(val_rows)

    decay, no_decay, linear = [], [], []
    for name, p in model.named_parameters():
        if name.startswith(("skip.", "anchor.", "bridge_in.", "bridge_out.", "through.")):
            linear.append(p)
        else:
            (decay if name.endswith("weight") else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": config.weight_decay},
              {"params": no_decay, "weight_decay": 0.0}]
    if config.skip_lr_scale > 0:
        groups.append({"params": linear, "weight_decay": 0.0,
                       "lr": config.lr * config.skip_lr_scale})
    else:
        for p in linear:
            p.requires_grad_(False)
    opt = torch.optim.AdamW(groups, lr=config.lr)
    max_lr = [g.get("lr", config.lr) for g in opt.param_groups]
    steps_per_epoch = math.ceil(train_rows.size / config.batch_size)
    total = steps_per_epoch * config.epochs
    if config.schedule == "onecycle":
        sched: torch.optim.lr_scheduler.LRScheduler = torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=max_lr, total_steps=total, pct_start=0.15, anneal_strategy="cos",
            div_factor=10.0, final_div_factor=100.0)
    elif config.schedule == "cosine":
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(step / total, 1))))
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    w = torch.ones(y_tr.shape[1])
    w[model.n_nodes:] = config.va_weight
    y_t = torch.as_tensor(y_tr)
    gen = torch.Generator().manual_seed(config.seed)

    def val_nu() -> float:
        vm, _ = predict(model, x_val, normalized=True)
        return float(((vm.astype(np.float64) - vm_val) ** 2).sum(axis=1).mean())

    best = val_nu()
    best_state = copy.deepcopy(model.state_dict())
    best_epoch = 0
    history: list[dict[str, float]] = [{"epoch": 0, "loss": float("nan"), "val_nu": best,
                                        "seconds": time.perf_counter() - t_start}]
    bar = tqdm(range(1, config.epochs + 1), desc=desc or f"train {config.model.arch}",
               unit="epoch", disable=not progress, leave=True)
    for epoch in bar:
        if config.fresh_noise and epoch > 1:
            x_tr = draw(epoch)
        x_t = torch.as_tensor(x_tr)
        model.train()
        perm = torch.randperm(x_t.shape[0], generator=gen)
        run = 0.0
        for a in range(0, x_t.shape[0], config.batch_size):
            idx = perm[a:a + config.batch_size]
            pred = model.forward_normalized(x_t[idx])
            loss = (((pred - y_t[idx]) ** 2) * w).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            run += float(loss.detach()) * idx.numel()
        nu = val_nu()
        history.append({"epoch": epoch, "loss": run / x_t.shape[0], "val_nu": nu,
                        "seconds": time.perf_counter() - t_start})
        if nu < best:
            best, best_epoch = nu, epoch
            best_state = copy.deepcopy(model.state_dict())
        bar.set_postfix(val_nu=f"{nu:.3g}", best=f"{best:.3g}")
        if epoch - best_epoch >= config.patience:
            break
        if config.max_seconds is not None and time.perf_counter() - t_start > config.max_seconds:
            break
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    seconds = time.perf_counter() - t_start
    eval_rows = split.test if split.test.size else split.val
    res = TrainResult(model=model, dataset=ds, split=split, config=config, history=history,
                      metrics={}, seconds=seconds, best_epoch=best_epoch)
    res.metrics = evaluate_model(res, eval_rows)
    res.metrics["split"] = "test" if split.test.size else "val"  # type: ignore[assignment]
    return res


@dataclass(frozen=True)
class TrainJob:
    """A network to train in a worker process (see :func:`train_parallel`).

    Attributes:
        folder: the model folder whose ``truth/`` the worker loads.
        scenario: the scenario (number, name or YAML path).
        config: the training configuration (its split and seed pick the rows).
        desc: a label for progress and errors.
    """

    folder: str
    scenario: str
    config: TrainConfig
    desc: str


def _run_job(job: TrainJob) -> dict[str, Any]:
    ds = Dataset.load(job.folder, job.scenario)
    res = train(ds, job.config, progress=False, desc=job.desc)
    return {"state": {k: v.detach().numpy() for k, v in res.model.state_dict().items()},
            "history": res.history, "metrics": res.metrics, "seconds": res.seconds,
            "best_epoch": res.best_epoch, "feature_mean": res.dataset.feature_mean,
            "feature_std": res.dataset.feature_std}


def _result_of(job: TrainJob, payload: dict[str, Any], truth: Truth | None) -> TrainResult:
    ds = Dataset.load(job.folder, job.scenario, truth=truth)
    ds.set_normalization(payload["feature_mean"], payload["feature_std"])
    model = build_model(ds, job.config.model)
    model.load_state_dict({k: torch.as_tensor(v) for k, v in payload["state"].items()})
    model.eval()
    split = ds.split(job.config.split, job.config.seed, job.config.val_fraction)
    return TrainResult(model=model, dataset=ds, split=split, config=job.config,
                       history=payload["history"], metrics=payload["metrics"],
                       seconds=payload["seconds"], best_epoch=payload["best_epoch"])


def train_parallel(jobs: Sequence[TrainJob], workers: int = 2, progress: bool = False,
                   truths: dict[str, Truth] | None = None) -> list[TrainResult]:
    """Train several networks at once, one per worker process (one torch thread each).

    Each worker loads its job's truth from disk and sends back the trained weights; the
    results are rebuilt here around ``truths[job.folder]`` where given (the same truth,
    already in memory). The results equal what :func:`train` gives for each job.

    Args:
        jobs: the networks.
        workers: processes; 1 trains them here, one after the other.
        progress: a bar over the networks (per epoch when ``workers`` is 1).
        truths: the truths in memory, by folder.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    truths = truths or {}
    out: list[TrainResult | None] = [None] * len(jobs)
    if workers <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            ds = Dataset.load(job.folder, job.scenario, truth=truths.get(job.folder))
            out[i] = train(ds, job.config, progress=progress, desc=job.desc)
        return out  # type: ignore[return-value]
    bar = tqdm(total=len(jobs), desc=f"training {len(jobs)} networks", unit="net",
               disable=not progress)
    # spawn: torch's threads in this process do not survive a fork safely
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(_run_job, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futs):
            i = futs[fut]
            out[i] = _result_of(jobs[i], fut.result(), truths.get(jobs[i].folder))
            bar.set_postfix_str(f"{jobs[i].desc}: nu {out[i].metrics['nu']:.3g}")  # type: ignore[union-attr]
            bar.update()
    bar.close()
    return out  # type: ignore[return-value]


def evaluate_model(res: TrainResult, rows: np.ndarray, missing: Missing | None = None,
                   ) -> dict[str, float]:
    """Metrics of a trained model on truth rows (fixed test noise of the run's seed)."""
    x = held_out_inputs(res.dataset, rows, res.config.seed, missing)
    vm, va = predict(res.model, x)
    vm_t, va_t = res.dataset.targets(rows)
    return metrics(vm, vm_t, va, va_t)


def error_vs_missing(res: TrainResult, rows: np.ndarray, counts: Sequence[int] = (0, 1, 2, 5, 10),
                     ) -> list[dict[str, float]]:
    """Accuracy against the number of load meters missing from every snapshot.

    For each count, every test snapshot loses that many power measurements, chosen at
    random (seeded), which take their training means with the indicator set.
    """
    out = []
    for c in counts:
        miss = Missing(count=int(c)) if c else None
        m = evaluate_model(res, rows, miss)
        out.append({"missing": int(c), **m})
    return out



def evaluate_on_truth(res: TrainResult, truth: Truth, rows: np.ndarray | None = None,
                      missing: Missing | None = None) -> dict[str, float]:
    """Metrics of a trained model on another simulated truth of the same feeder.

    For operating points the model never saw, e.g. a year simulated with another
    profile seed. The inputs are drawn with the run's test noise stream.

    Raises:
        DsseError: the truth belongs to another feeder.
    """
    other = res.dataset.with_truth(truth)
    rows = np.arange(other.steps) if rows is None else np.asarray(rows)
    x = held_out_inputs(other, rows, res.config.seed, missing)
    vm, va = predict(res.model, x)
    vm_t, va_t = other.targets(rows)
    return metrics(vm, vm_t, va, va_t)


def baseline_metrics(res: TrainResult, rows: np.ndarray, truth: Truth | None = None,
                     ridge_alpha: float = 1e-3, missing: Missing | None = None,
                     ) -> dict[str, dict[str, float]]:
    """``mean`` and ``ridge`` fitted on the run's training rows, scored on the same inputs.

    The ridge map sees one noise draw of the training rows (all meters present) through
    the same normalized input vector as the network; both are scored on exactly the test
    inputs :func:`evaluate_model` uses (or those of ``truth``'s rows).
    """
    from training.baselines import MeanBaseline, RidgeBaseline

    ds = res.dataset
    train_rows = res.split.train
    vm_tr, va_tr = ds.targets(train_rows)
    x_tr = ds.inputs(train_rows, seed=res.config.seed, stream=STREAM_TRAIN, epoch=0,
                     normalized=True)
    models = {"mean": MeanBaseline.fit(vm_tr, va_tr),
              "ridge": RidgeBaseline.fit(x_tr, vm_tr, va_tr, alpha=ridge_alpha)}
    target = ds if truth is None else ds.with_truth(truth)
    x = ds.normalize(held_out_inputs(target, rows, res.config.seed, missing))
    vm_t, va_t = target.targets(rows)
    out = {}
    for name, m in models.items():
        vm, va = m.predict(x)
        out[name] = metrics(vm, vm_t, va, va_t)
    return out
