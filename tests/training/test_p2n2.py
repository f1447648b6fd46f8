"""PAWNN/P2N2 models, datasets, training, ONNX export and the train/describe commands."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from itertools import pairwise

import numpy as np
import pytest
import torch

from grid.features import InputLayout
from grid.measurements import parse_snapshot
from grid.topology import Topology, layout_input_buses
from tests.conftest import MODEL_DIR
from training.dataset import Dataset, Missing, make_split
from training.models import MaskedLinear, ModelConfig
from training.train import (
    TrainConfig,
    build_model,
    error_vs_missing,
    evaluate_model,
    held_out_inputs,
    metrics,
    predict,
    train,
)

STEPS = 480


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory):
    """The IEEE 123 feeder with the first STEPS steps of the year simulated."""
    from training.simulate import simulate

    d = tmp_path_factory.mktemp("ieee123")
    shutil.copy(MODEL_DIR / "feeder.json", d / "feeder.json")
    simulate(d, snapshots=STEPS, workers=1, progress=False)
    return d


def _tiny(arch: str = "p2n2", **kw) -> TrainConfig:
    model = ModelConfig(arch=arch, width=1, skip="field")
    base = TrainConfig(model=model, epochs=4, batch_size=64, lr=2e-3, patience=10,
                       skip_draws=2, skip_lr_scale=0.0, max_seconds=60,
                       missing=Missing(share=0.5, max_count=5))
    return replace(base, **kw)


@pytest.fixture(scope="module")
def trained(small_dir):
    ds = Dataset.load(small_dir, "1")
    return train(ds, _tiny())


def test_masked_weights_are_zero_and_stay_zero():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    mask = rng.random((12, 9)) < 0.3
    mask[0] = False  # a row with nothing to read
    lin = MaskedLinear(mask)
    assert (lin.weight.detach().numpy()[~mask] == 0).all()
    assert (lin.weight.detach().numpy()[mask] != 0).all()
    opt = torch.optim.AdamW(lin.parameters(), lr=0.05, weight_decay=0.1)
    x = torch.randn(64, 9)
    y = torch.randn(64, 12)
    for _ in range(50):
        loss = ((lin(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        assert (lin.weight.grad.numpy()[~mask] == 0).all()
        opt.step()
    w = lin.weight.detach().numpy()
    assert (w[~mask] == 0.0).all()
    assert lin.n_params() == int(mask.sum()) + 12
    # the layer computes x @ (W * mask).T + b even if a masked weight is set by hand
    with torch.no_grad():
        lin.weight[0, 0] = 5.0
    out = lin(x).detach().numpy()
    np.testing.assert_allclose(out[:, 0], lin.bias.detach().numpy()[0], atol=1e-6)


@pytest.mark.parametrize(("arch", "rule"), [("p2n2", "node"), ("p2n2", "partition"),
                                            ("pawnn", "node")])
def test_model_structure_follows_the_topology(ieee123, small_dir, arch, rule):
    ds = Dataset.load(small_dir, "1")
    topo = Topology.from_feeder(ieee123, depth_rule=rule)
    im = topo.input_mask(layout_input_buses(ieee123, ds.plan, ds.layout))
    k = 2
    config = ModelConfig(arch=arch, width=k, skip="none", anchor=True, depth_rule=rule)
    model = build_model(ds, config, topo=Topology.from_feeder(ieee123))
    assert model.topology.depth_rule == rule
    assert model.n_layers == 18
    assert model.n_active == topo.active(arch).sum(axis=1).tolist()
    assert model.n_params() == topo.parameter_count(arch, im, k, anchor=arch == "p2n2")
    # the width kron: each node's k x k block is all on or all off
    # the chunks of every hidden layer put together are the layer's admittance mask
    order = model.order.numpy()
    act = topo.active(arch)
    hm = topo.hidden_masks(arch)
    for layer, (chunks, windows) in enumerate(zip(model.hidden, model.hidden_windows,
                                                  strict=True), start=1):
        rows, cols = order[act[layer][order]], order[act[layer - 1][order]]
        full = np.zeros((rows.size * k, cols.size * k))
        r = 0
        for lin, (a, b) in zip(chunks, windows, strict=True):
            m = lin.mask.numpy()
            full[r:r + m.shape[0], a:b] = m
            r += m.shape[0]
        assert r == rows.size * k
        node = hm[layer - 1][rows][:, cols].toarray()
        np.testing.assert_array_equal(full, np.kron(node, np.ones((k, k))))
    if arch == "pawnn" or rule == "node":
        # the largest partition and the rest, apart from bus 60: two chunks and a small one
        assert max(len(c) for c in model.hidden) == 3
        dense = sum(lin.mask.numel() for c in model.hidden for lin in c)
        assert dense < 0.6 * sum(a * b for a, b in zip(model.n_active[1:], model.n_active[:-1],
                                                         strict=False)) * k * k
    x = torch.as_tensor(ds.inputs(np.arange(5)))
    vm, va = model(x)
    assert vm.shape == (5, 247) and va.shape == (5, 247)


def test_p2n2_has_fewer_parameters_than_pawnn(small_dir):
    ds = Dataset.load(small_dir, "1")
    p = build_model(ds, ModelConfig(arch="p2n2", width=2, skip="none", anchor=False,
                                    depth_rule="partition"))
    pa = build_model(ds, ModelConfig(arch="p2n2", width=2, skip="none", anchor=True,
                                     depth_rule="partition"))
    pn = build_model(ds, ModelConfig(arch="p2n2", width=2, skip="none", anchor=True))
    w = build_model(ds, ModelConfig(arch="pawnn", width=2, skip="none"))
    assert p.n_params() < 0.88 * w.n_params()
    assert p.n_params() < pa.n_params() < 0.92 * w.n_params()
    assert p.n_active[-1] == 103 and w.n_active[-1] == 247
    # the node rule keeps only the partitions' peripheries to the last layer
    assert pn.n_params() < 0.78 * w.n_params()
    assert pn.n_active[-1] < 30


def test_splits():
    s = make_split(35_040, "random", seed=3)
    assert s.test.size == 3504 and s.train.size + s.val.size == 35_040 - 3504
    assert len(set(s.train) | set(s.val) | set(s.test)) == 35_040
    c = make_split(35_040, "chronological", seed=3, start="2023-01-01T00:00:00")
    assert c.test.size == 31 * 96 and c.test.min() == 334 * 96
    assert max(c.train.max(), c.val.max()) < c.test.min()
    a = make_split(1000, "all")
    assert a.test.size == 0 and a.train.size + a.val.size == 1000
    assert np.array_equal(make_split(500, "random", 1).train, make_split(500, "random", 1).train)


def test_dataset_draws_and_missing_meters(small_dir):
    ds = Dataset.load(small_dir, "3")
    rows = np.arange(40)
    ds.fit_normalization(rows)
    x1 = ds.inputs(rows, seed=1, epoch=0)
    assert x1.shape == (40, ds.layout.size) and x1.dtype == np.float32
    np.testing.assert_array_equal(x1, ds.inputs(rows, seed=1, epoch=0))
    assert not np.array_equal(x1, ds.inputs(rows, seed=1, epoch=1))
    vm, va = ds.targets(rows)
    np.testing.assert_allclose(vm, np.abs(ds.truth.voltages_pu[:40]))
    assert va.min() > -180 and va.max() <= 180
    xm = ds.inputs(rows, seed=1, epoch=0, missing=Missing(count=4))
    ind = xm[:, ds.layout.n_features:]
    kinds = np.array(ds.layout.kinds)
    assert (ind.sum(axis=1) == 4).all()
    assert (ind[:, kinds != "power"] == 0).all()
    cols = ds.power_feature_columns()
    miss_cols = np.repeat(ind[:, kinds == "power"] > 0, 2, axis=1)
    np.testing.assert_allclose(xm[:, cols][miss_cols],
                               np.tile(ds.layout.defaults[cols], (40, 1))[miss_cols])
    keep = ~np.repeat(ind > 0, [2] * len(kinds), axis=1)
    nf = ds.layout.n_features
    np.testing.assert_array_equal(xm[:, :nf][keep], x1[:, :nf][keep])


def test_training_beats_the_mean_and_keeps_masks(trained):
    res = trained
    ds = res.dataset
    rows = res.split.test
    vm_t, _ = ds.targets(rows)
    mean_nu = metrics(np.tile(ds.vm_pu[res.split.train].mean(axis=0), (rows.size, 1)), vm_t)["nu"]
    assert res.metrics["nu"] < 0.05 * mean_nu
    assert res.metrics["va_mae_deg"] < 0.05
    assert set(res.metrics) >= {"nu", "mae_pu", "rmse_pu", "max_pu", "va_mae_deg"}
    for lay in res.model.masked_layers():
        w = lay.weight.detach().numpy()
        assert (w[lay.mask.numpy() == 0] == 0.0).all()
    assert len(res.history) >= 2 and res.best_epoch <= len(res.history) - 1


def test_training_is_reproducible(small_dir):
    ds = Dataset.load(small_dir, "1")
    cfg = _tiny(epochs=1, skip_draws=1, train_rows=150)
    a, b = train(ds, cfg), train(ds, cfg)
    assert a.metrics["nu"] == b.metrics["nu"]
    for pa, pb in zip(a.model.parameters(), b.model.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_error_grows_with_missing_meters(trained):
    rows = trained.split.test
    curve = error_vs_missing(trained, rows, counts=(0, 10, 40))
    assert [c["missing"] for c in curve] == [0, 10, 40]
    assert curve[0]["nu"] == pytest.approx(evaluate_model(trained, rows)["nu"])
    assert curve[0]["nu"] < curve[2]["nu"]


def test_onnx_export_matches_torch_and_manifest_shape(trained, tmp_path):
    import onnx

    from training.export import export, onnx_session

    onnx_path, man_path = export(trained, tmp_path)
    assert onnx_path.name == "p2n2.onnx" and man_path.name == "manifest.json"
    onnx.checker.check_model(onnx.load(str(onnx_path)), full_check=True)
    man = json.loads(man_path.read_text())
    ds = trained.dataset
    assert man["format"] == "dsse-p2n2/1"
    assert man["feeder"] == "ieee123" and man["feeder_sha256"] == ds.feeder.sha256
    assert man["arch"] == "p2n2"
    assert man["scenario"] == ds.plan.scenario.to_dict()
    assert man["input_size"] == ds.layout.size
    assert [i["id"] for i in man["inputs"]] == list(ds.layout.ids)
    assert man["outputs"] == {"nodes": ds.feeder.nodes}
    assert man["onnx"]["file"] == "p2n2.onnx" and man["onnx"]["input"] == "x"
    assert man["onnx"]["outputs"] == ["vm_pu", "va_deg"]
    import hashlib

    assert man["onnx"]["sha256"] == hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    assert isinstance(man["params"], int) and man["params"] == trained.model.n_params()
    assert set(man["metrics"]) >= {"nu", "mae_pu", "rmse_pu", "max_pu", "va_mae_deg"}
    assert len(man["training_data_sha256"]) == 64 and isinstance(man["version"], str)

    # 1,000 snapshots (the small truth drawn with fresh noise, some meters missing)
    rows = np.resize(np.arange(ds.steps), 1000)
    x = ds.inputs(rows, seed=9, epoch=0, missing=Missing(share=0.3, max_count=5))
    sess = onnx_session(onnx_path)
    vm_o, va_o = sess.run(["vm_pu", "va_deg"], {"x": x})
    vm_t, va_t = predict(trained.model, x)
    assert vm_o.shape == (1000, 247)
    np.testing.assert_allclose(vm_o, vm_t, rtol=0, atol=1e-5)
    np.testing.assert_allclose(va_o, va_t, rtol=0, atol=1e-5)
    # a snapshot's answer does not depend on the batch it came in, to the bit
    for i in (0, 1, 517, 999):
        vm_1, va_1 = sess.run(["vm_pu", "va_deg"], {"x": x[i:i + 1]})
        assert np.array_equal(vm_1[0], vm_o[i]) and np.array_equal(va_1[0], va_o[i])
    vm_3, va_3 = sess.run(["vm_pu", "va_deg"], {"x": x[5:8]})
    assert np.array_equal(vm_3, vm_o[5:8]) and np.array_equal(va_3, va_o[5:8])


def _banded(n: int, half: int) -> np.ndarray:
    i = np.arange(n)
    return np.abs(i[:, None] - i[None, :]) <= half


def _with_empty_rows() -> np.ndarray:
    m = _banded(40, 2)
    m[10:25] = False
    return m


def _two_sides() -> np.ndarray:
    m = np.zeros((60, 50), dtype=bool)
    m[:30, :20] = _banded(30, 3)[:, :20]
    m[30:, 25:] = _banded(30, 4)[:, :25]
    m[:, -1] = True  # every row reads one column far away (a PMU's)
    return m


@pytest.mark.parametrize("mask", [
    _banded(50, 3), _with_empty_rows(), _two_sides(), np.zeros((7, 9), dtype=bool),
    np.ones((12, 5), dtype=bool), np.eye(1, 30, 29, dtype=bool)],
    ids=["banded", "empty-rows", "two-sides", "all-zero", "dense", "one-row"])
@pytest.mark.parametrize("overhead", [0.0, 16.0, 1e9])
def test_row_blocks_cover_every_row_and_every_nonzero(mask: np.ndarray, overhead: float):
    from training.export import row_blocks

    blocks = row_blocks(mask, overhead)
    assert blocks[0][0] == 0 and blocks[-1][1] == mask.shape[0]
    assert all(a[1] == b[0] for a, b in pairwise(blocks))  # contiguous, in order
    kept = np.zeros_like(mask)
    for r0, r1, c0, c1 in blocks:
        assert r1 > r0 and 0 <= c0 < c1 <= mask.shape[1]
        kept[r0:r1, c0:c1] = True
    assert not (mask & ~kept).any()  # no nonzero falls outside its block's window
    stored = sum((r1 - r0) * (c1 - c0) for r0, r1, c0, c1 in blocks)
    if overhead >= 1e9:
        assert len(blocks) == 1
    if overhead == 0.0:  # free blocks: nothing stored beyond each row's own span
        spans = [np.flatnonzero(r) for r in mask]
        assert stored == sum(max(s[-1] - s[0] + 1, 1) if s.size else 1 for s in spans)


def test_the_exported_graph_stores_the_blocks_not_the_masks(trained, tmp_path):
    import onnx
    from onnx import numpy_helper

    from training.export import export_onnx

    path = export_onnx(trained.model, tmp_path / "m.onnx")
    graph = onnx.load(str(path)).graph
    stored = sum(numpy_helper.to_array(t).size for t in graph.initializer
                 if len(t.dims) == 2)
    dense = sum(lay.mask.numel() for lay in trained.model.masked_layers())
    nonzero = sum(int(lay.mask.sum()) for lay in trained.model.masked_layers())
    assert nonzero < stored < dense


def test_manifest_layout_serves_a_snapshot_like_training(trained, tmp_path):
    from training.export import export, onnx_session
    from training.snapshots import snapshot_from_truth

    onnx_path, man_path = export(trained, tmp_path, onnx_name="m.onnx", manifest_name="m.json")
    man = json.loads(man_path.read_text())
    layout = InputLayout.from_manifest(man["inputs"])
    ds = trained.dataset
    assert layout.ids == ds.layout.ids
    np.testing.assert_allclose(layout.defaults, ds.layout.defaults)
    body = snapshot_from_truth(ds.plan, ds.truth, 7, 7, seed=3, noiseless=False,
                               with_truth=False)
    body["measurements"] = [m for m in body["measurements"] if m["id"] != "load-S1a"]
    meas = parse_snapshot(ds.feeder, body, defaults=ds.plan)
    x, imputed, ignored = layout.encode(meas)
    assert imputed == ["load-S1a"] and ignored == []
    vm_o, _ = onnx_session(onnx_path).run(["vm_pu", "va_deg"], {"x": x[None, :]})
    err = np.abs(vm_o[0] - ds.vm_pu[7])
    assert err.max() < 0.01


def test_train_and_describe_commands(small_dir, tmp_path):
    from typer.testing import CliRunner

    from dsse.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["describe", str(small_dir), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["layers"] == 18
    assert [p["diameter_hops"] for p in d["partitions"]] == [16, 18, 5, 2]
    pc = d["parameters"]
    assert pc["p2n2"]["network"] < pc["pawnn"]["network"] < pc["dense"]["network"]
    r = runner.invoke(app, ["describe", str(small_dir)])
    assert r.exit_code == 0 and "layers: 18" in r.output
    r = runner.invoke(app, ["train", str(small_dir), "--scenario", "2", "--arch", "pawnn",
                            "--quick", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "pawnn.manifest.json").read_text())
    assert man["arch"] == "pawnn" and man["scenario"]["name"] == "scenario-2"
    assert (tmp_path / "pawnn.onnx").is_file()
    r = runner.invoke(app, ["train", str(small_dir), "--arch", "mlp", "--quick"])
    assert r.exit_code == 1 and "--arch must be p2n2 or pawnn" in r.output


def test_test_inputs_are_shared_and_fixed(trained):
    rows = trained.split.test[:10]
    a = held_out_inputs(trained.dataset, rows, 0)
    b = held_out_inputs(trained.dataset, rows, 0)
    np.testing.assert_array_equal(a, b)
    m = held_out_inputs(trained.dataset, rows, 0, Missing(count=3))
    nf = trained.dataset.layout.n_features
    assert (m[:, nf:].sum(axis=1) == 3).all()


def test_baselines_and_other_truth_use_the_same_inputs(trained):
    from training.train import baseline_metrics, evaluate_on_truth

    rows = trained.split.test
    same = evaluate_on_truth(trained, trained.dataset.truth, rows)
    assert same["nu"] == pytest.approx(evaluate_model(trained, rows)["nu"], rel=1e-9)
    base = baseline_metrics(trained, rows)
    assert base["ridge"]["nu"] < 0.05 * base["mean"]["nu"]
    assert base["mean"]["snapshots"] == rows.size


def test_train_parallel_gives_what_train_gives(small_dir, tmp_path):
    from training.export import export
    from training.train import TrainJob, default_config, train_parallel

    design = default_config("p2n2").model  # node depth rule, partition path, bridge
    assert design.skip == "partition" and design.bridge_rank > 0
    jobs = [TrainJob(str(small_dir), "1", _tiny(epochs=2, max_seconds=None, model=design),
                     "p2n2 scenario 1"),
            TrainJob(str(small_dir), "2", _tiny("pawnn", epochs=2, max_seconds=None),
                     "pawnn scenario 2")]
    parallel = train_parallel(jobs, workers=2)
    for job, res in zip(jobs, parallel, strict=True):
        alone = train(Dataset.load(small_dir, job.scenario), job.config)
        assert res.config == job.config and res.best_epoch == alone.best_epoch
        assert res.metrics == alone.metrics
        np.testing.assert_array_equal(res.dataset.feature_mean, alone.dataset.feature_mean)
        np.testing.assert_array_equal(res.split.test, alone.split.test)
        for k, v in alone.model.state_dict().items():
            assert torch.equal(res.model.state_dict()[k], v), k
        x = res.dataset.inputs(res.split.test[:20], seed=1)
        np.testing.assert_array_equal(predict(res.model, x)[0], predict(alone.model, x)[0])
    # the rebuilt design exports, and onnxruntime agrees with torch (export checks it)
    onnx_path, _ = export(parallel[0], tmp_path)
    assert onnx_path.is_file()


def test_auto_construction_on_ieee123_is_the_papers_network(small_dir):
    ds = Dataset.load(small_dir, "1")
    auto = build_model(ds, ModelConfig(arch="p2n2", width=1, skip="partition"))
    paper = build_model(ds, ModelConfig(arch="p2n2", width=1, skip="partition", reduce="none",
                                        max_layers=None))
    assert auto.through is None and auto.n_core == auto.n_nodes == 247
    assert auto.n_layers == paper.n_layers == 18 and auto.n_active == paper.n_active
    assert auto.n_params() == paper.n_params()
    for (ka, va), (kp, vp) in zip(auto.state_dict().items(), paper.state_dict().items(),
                                  strict=True):
        assert ka == kp and va.shape == vp.shape
        if ka.endswith("mask"):
            assert torch.equal(va, vp), ka


@pytest.fixture(scope="module")
def reduced(small_dir):
    ds = Dataset.load(small_dir, "1")
    return train(ds, _tiny(epochs=2, model=ModelConfig(arch="p2n2", width=1, skip="partition",
                                                       anchor=True, reduce="chains")))


def test_reduced_model_reads_eliminated_nodes_through_their_chain_ends(reduced, ieee123):
    from grid.topology import layout_input_buses as lib

    m = reduced.model
    cons = m.construction
    assert m.n_nodes == 247 and m.n_core == 224 and m.n_layers == 17
    elim = cons.eliminated_nodes
    assert elim.size == 23 and m.through is not None
    # every parameter the construction counts is in the model
    ds = reduced.dataset
    im = cons.input_mask(lib(ieee123, ds.plan, ds.layout))
    linear = cons.core.linear_path_count("p2n2", im, "partition")
    assert m.n_params() == cons.parameter_count("p2n2", im, 1, anchor=True) + linear
    # the through readout is the physics of the elimination: from the true voltages of
    # the chain ends it gives the true voltages of the buses between them
    rows = reduced.split.test
    vm_t, va_t = ds.targets(rows)
    y = np.concatenate([vm_t, va_t], axis=1)
    mean, std = m.out_mean.numpy(), m.out_std.numpy()
    src = m.core_cols.numpy()[m.through_cols.numpy()]
    tgt = np.concatenate([elim, 247 + elim])
    with torch.no_grad():
        yn = m.through(torch.as_tensor((y - mean)[:, src] / std[src], dtype=torch.float32))
    ye = yn.numpy() * std[tgt] + mean[tgt]
    assert np.abs(ye[:, :elim.size] - vm_t[:, elim]).max() < 1e-4
    assert np.abs(ye[:, elim.size:] - va_t[:, elim]).max() < 0.01
    # so the estimates of eliminated nodes are as good as those of the nodes kept
    x = held_out_inputs(ds, rows, 0)
    vm, _ = predict(m, x)
    mae = np.abs(vm - vm_t).mean(axis=0)
    assert mae[elim].mean() < 1.5 * mae[cons.kept_nodes].mean()
    assert reduced.metrics["nu"] < 2e-5


def test_reduced_model_exports_and_onnxruntime_agrees(reduced, tmp_path):
    from training.export import export, onnx_session

    onnx_path, man_path = export(reduced, tmp_path)  # raises if onnxruntime disagrees
    man = json.loads(man_path.read_text())
    assert man["model"]["reduce"] == "chains" and man["topology"]["layers"] == 17
    assert len(man["outputs"]["nodes"]) == 247
    x = held_out_inputs(reduced.dataset, reduced.split.test[:50], 0).astype(np.float32)
    vm_o, _ = onnx_session(onnx_path).run(None, {"x": x})
    vm_t, _ = predict(reduced.model, x)
    np.testing.assert_allclose(vm_o, vm_t, atol=1e-5)


def test_describe_reports_the_construction(small_dir):
    from typer.testing import CliRunner

    from dsse.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["describe", str(small_dir), "--reduce", "chains", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    c = d["construction"]
    assert c["reduced"] and c["buses_kept"] == 112 and c["buses_eliminated"] == 8
    assert c["layers_unreduced"] == 18 and d["layers"] == 17 and c["hop_stride"] == 1
    r = runner.invoke(app, ["describe", str(small_dir), "--reduce", "none", "--max-layers", "6"])
    assert r.exit_code == 0, r.output
    assert "hop stride 3: 18 hops deep" in r.output and "layers: 6" in r.output
    r = runner.invoke(app, ["describe", str(small_dir), "--reduce", "kron", "--max-layers", "-1"])
    assert r.exit_code == 1
    assert "--reduce must be one of auto, chains, none" in r.output
    assert "--max-layers must be 0 (no cap) or more" in r.output


def test_the_bridge_of_a_large_feeder_takes_the_same_leading_directions():
    from training.train import leading_directions

    rng = np.random.default_rng(3)
    a = rng.standard_normal((600, 40)) @ (rng.standard_normal((40, 300))
                                          * np.geomspace(10, 0.01, 300))
    full = leading_directions(a, 8)
    sparse = leading_directions(a, 8, full_max=0)
    assert full.shape == sparse.shape == (300, 8)
    np.testing.assert_allclose(sparse @ sparse.T, full @ full.T, atol=1e-8)


def test_scale_table_reports_the_construction_of_each_feeder(small_dir, tmp_path):
    from dsse.cmd_train import describe_model_dir
    from training.scale import scale_table

    rows = scale_table([small_dir], tmp_path / "scale", train=False, command="dsse scale X")
    (row,) = rows
    d = describe_model_dir(small_dir)
    assert row["nodes"] == 247 and row["layers"] == row["layers_paper"] == 18
    assert row["buses_kept"] == 120 and row["hop_stride"] == 1 and not row["reduced"]
    assert row["params_total"] == d["parameters"]["p2n2"]["total"]
    assert "train_quick_s" not in row
    md = (tmp_path / "scale.md").read_text()
    assert "`dsse scale X`" in md
    assert f"| ieee123 | `{small_dir.name}` | 247 | 120 | 120 | 18 | 18 | 1 |" in md
    assert json.loads((tmp_path / "scale.json").read_text()) == rows


def test_a_large_network_is_laid_out_in_breadth_first_blocks():
    from training.models import BLOCK_NODES, BLOCKED_ABOVE, Normalization, PhysicsAwareNet

    rng = np.random.default_rng(5)
    buses = [f"b{i}" for i in range(560)]
    edges = [(buses[i], buses[int(rng.integers(max(0, i - 6), i))]) for i in range(1, 560)]
    node_bus = [b for b in buses for _ in range(3)]
    topo = Topology(buses, edges, node_bus, ["b0", "b300"], "node")
    assert topo.n_nodes > BLOCKED_ABOVE
    im = topo.input_mask([(b,) for b in buses])
    n, n_in = topo.n_nodes, len(buses)
    norm = Normalization(np.zeros(n_in), np.ones(n_in), np.zeros(2 * n), np.ones(2 * n))
    model = PhysicsAwareNet(topo, im, ModelConfig(arch="p2n2", width=1, skip="none"), norm)
    assert model.n_params() == topo.parameter_count("p2n2", im, 1, anchor=True)
    order, act, hm = model.order.numpy(), topo.active("p2n2"), topo.hidden_masks("p2n2")
    dense = 0
    for layer, (chunks, windows) in enumerate(zip(model.hidden, model.hidden_windows,
                                                  strict=True), start=1):
        rows, cols = order[act[layer][order]], order[act[layer - 1][order]]
        full = np.zeros((rows.size, cols.size))
        r = 0
        for lin, (a, b) in zip(chunks, windows, strict=True):
            m = lin.mask.numpy()
            full[r:r + m.shape[0], a:b] = m
            r += m.shape[0]
            dense += m.size
        assert len(chunks) >= rows.size // BLOCK_NODES
        np.testing.assert_array_equal(full, hm[layer - 1][rows][:, cols].toarray())
    # the blocks read windows, a fraction of dense layers
    assert dense < 0.5 * sum(a * b for a, b in zip(model.n_active[1:], model.n_active[:-1],
                                                    strict=False))
    x = torch.randn(4, n_in)
    vm, va = model(x)
    assert vm.shape == va.shape == (4, n)
