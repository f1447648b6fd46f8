"""The ONNX-served P2N2 model: its inputs are InputLayout.encode's, batches equal singles."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from grid.errors import InvalidMeasurement, ModelError
from grid.feeder import Feeder
from grid.measurements import MeasurementBlock, parse_snapshot
from service.p2n2 import BATCH_SESSION_MIN_ROWS, P2N2Model

URL = "/v1/feeders/ieee123/estimate"


@pytest.fixture(scope="module")
def model(standin_models: Path, ieee123: Feeder) -> P2N2Model:
    return P2N2Model(standin_models / "ieee123", ieee123)


def snapshots(snapshot: Callable[..., dict[str, Any]]) -> list[dict[str, Any]]:
    return [snapshot("1", 4242), snapshot("1", 100, seed=3), snapshot("2", 20000),
            snapshot("3", 30000)]


def test_inputs_are_input_layout_encode(model: P2N2Model, ieee123: Feeder,
                                        snapshot: Callable[..., dict[str, Any]]) -> None:
    batch = []
    for body in snapshots(snapshot):
        ms = parse_snapshot(ieee123, body, model.plan)
        batch.append(ms)
        x, imputed, ignored = model.layout.encode(ms)
        x1, imp1, ign1, problems = model.encode_batch([ms])
        assert not problems
        np.testing.assert_array_equal(x1[0], x)
        assert (imp1[0], ign1[0]) == (imputed, ignored)
    xb, *_ = model.encode_batch(batch)
    assert xb.dtype == np.float32 and xb.shape == (4, model.layout.size)
    np.testing.assert_array_equal(xb, np.stack([model.layout.encode(ms)[0] for ms in batch]))


def test_batch_equals_single(model: P2N2Model, ieee123: Feeder,
                             snapshot: Callable[..., dict[str, Any]]) -> None:
    batch = [parse_snapshot(ieee123, b, model.plan) for b in snapshots(snapshot)]
    many = model.estimate_batch(batch)
    for ms, est in zip(batch, many, strict=True):
        one = model.estimate(ms)
        np.testing.assert_array_equal(one.v_pu, est.v_pu)
        a, b = one.to_json(), est.to_json()
        a.pop("elapsed_ms")
        b.pop("elapsed_ms")
        assert a == b
    assert many[3].imputed and all(i.startswith("load-") for i in many[3].imputed)


def test_batch_names_the_snapshots_it_refuses(model: P2N2Model, ieee123: Feeder,
                                              snapshot: Callable[..., dict[str, Any]]) -> None:
    good = parse_snapshot(ieee123, snapshot(), model.plan)
    zi_only = [m for m in good if m.kind == "zero_injection"]
    with pytest.raises(InvalidMeasurement) as exc:
        model.estimate_batch([good, zi_only, good])
    assert exc.value.problems == ["snapshots[1]: none of the P2N2 model's inputs is in the "
                                  "snapshot; it cannot estimate from defaults alone"]


def test_threads_are_configurable(standin_models: Path, ieee123: Feeder) -> None:
    m = P2N2Model(standin_models / "ieee123", ieee123, intra_op_num_threads=2)
    assert m.session.get_session_options().intra_op_num_threads == 2
    assert m.batch_session is m.session


@pytest.mark.parametrize("folder", ["standin", "shipped"])
def test_big_batches_on_more_threads_equal_single_calls(
        folder: str, standin_models: Path, ieee123: Feeder,
        snapshot: Callable[..., dict[str, Any]]) -> None:
    root = standin_models if folder == "standin" else Path(__file__).parents[2] / "models"
    m = P2N2Model(root / "ieee123", ieee123, batch_threads=2)
    assert m.batch_session is not m.session
    assert m.batch_session.get_session_options().intra_op_num_threads == 2
    batch = [parse_snapshot(ieee123, snapshot("1", 97 * k, seed=k), m.plan)
             for k in range(BATCH_SESSION_MIN_ROWS + 6)]
    many = m.estimate_batch(batch)
    for k in (0, 1, 33, len(batch) - 1):
        one = m.estimate(batch[k])
        assert np.array_equal(one.vm_pu, many[k].vm_pu)
        assert np.array_equal(one.va_deg, many[k].va_deg)
        assert one.to_json_bytes().split(b',"elapsed_ms"')[0] == \
            many[k].to_json_bytes().split(b',"elapsed_ms"')[0]


def test_model_for_another_feeder_version_is_refused(standin_models: Path, ieee123: Feeder,
                                                     tmp_path: Path) -> None:
    man = json.loads((standin_models / "ieee123" / "manifest.json").read_text())
    man["feeder_sha256"] = "f" * 64
    man["inputs"][0]["features"] = ["v_re_pu"]
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelError) as exc:
        P2N2Model(tmp_path, ieee123, onnx_path=standin_models / "ieee123" / "p2n2.onnx")
    assert "feeder_sha256 differs" in str(exc.value) and "features" in str(exc.value)


def test_http_batch_equals_single_calls(client: TestClient,
                                        snapshot: Callable[..., dict[str, Any]]) -> None:
    bodies = snapshots(snapshot)
    for method in ("p2n2", "auto"):
        r = client.post(URL + "/batch", json={"snapshots": bodies, "method": method})
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["feeder"] == "ieee123" and len(doc["estimates"]) == len(bodies)
        for body, est in zip(bodies, doc["estimates"], strict=True):
            one = client.post(URL, params={"method": method}, json=body)
            assert one.status_code == 200, one.text
            single = one.json()
            single.pop("elapsed_ms")
            est.pop("elapsed_ms")
            assert est == single


def test_http_batch_method_per_snapshot_must_agree(client: TestClient,
                                                   snapshot: Callable[..., dict[str, Any]]) -> None:
    body = snapshot()
    body["method"] = "wls"
    r = client.post(URL + "/batch?method=p2n2", json={"snapshots": [body]})
    assert r.status_code == 422
    assert "differs from the batch's 'p2n2'" in r.json()["error"]["details"][0]


def test_blocks_encode_as_measurement_lists(model: P2N2Model, ieee123: Feeder,
                                            snapshot: Callable[..., dict[str, Any]]) -> None:
    from service.snapshot import SnapshotParser

    parser = SnapshotParser(ieee123, model.plan)
    bodies = snapshots(snapshot)
    blocks = [parser.parse(b) for b in bodies]
    lists = [parse_snapshot(ieee123, b, model.plan) for b in bodies]
    assert any(isinstance(b, MeasurementBlock) for b in blocks)
    mixed = [blocks[0], lists[1], blocks[2], lists[3], blocks[0]]
    xb, imp_b, ign_b, prob_b = model.encode_batch(mixed)
    xl, imp_l, ign_l, prob_l = model.encode_batch(lists[:4] + lists[:1])
    np.testing.assert_array_equal(xb, xl)
    assert (imp_b, ign_b, prob_b) == (imp_l, ign_l, prob_l)
    model.check(blocks[0], allow_unknown=False)  # kept per layout: the same verdict
    model.check(blocks[0], allow_unknown=False)


def test_one_block_is_prepared_as_a_batch_would_be(
        model: P2N2Model, ieee123: Feeder, snapshot: Callable[..., dict[str, Any]]) -> None:
    import time

    from service.snapshot import SnapshotParser

    parser = SnapshotParser(ieee123, model.plan)
    blocks = [parser.parse(b) for b in snapshots(snapshot)]
    assert all(isinstance(b, MeasurementBlock) for b in blocks)
    for block in blocks:  # scenario 3's leaves loads out: imputed ids
        one = model._prepare_one(block, time.perf_counter())
        assert one is not None
        x, imputed, ignored, problems = model.encode_batch([block, block])
        assert not problems
        np.testing.assert_array_equal(one.x, x[:1])
        assert one.x.dtype == np.float32
        assert (one.imputed, one.ignored, one.ok) == (imputed[:1], ignored[:1], [0])
    assert any(model._prepare_one(b, 0.0).imputed[0] for b in blocks)  # type: ignore[union-attr]
    # the batch path speaks for what the model cannot take, and for measurement lists
    lists = parse_snapshot(ieee123, snapshots(snapshot)[0], model.plan)
    assert model._prepare_one(lists, 0.0) is None
    huge = MeasurementBlock(blocks[0].layout, blocks[0].values * 1e300, blocks[0].sigmas)
    assert model._prepare_one(huge, 0.0) is None
    with pytest.raises(InvalidMeasurement, match="beyond float32"):
        model.estimate(huge)


def test_async_estimates_equal_sync_ones_batched_or_not(
        model: P2N2Model, ieee123: Feeder, snapshot: Callable[..., dict[str, Any]]) -> None:
    import asyncio

    def timeless(doc: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in doc.items() if k != "elapsed_ms"}

    batch = [parse_snapshot(ieee123, b, model.plan) for b in snapshots(snapshot)]
    want = [timeless(e.to_json()) for e in model.estimate_many(batch)]  # type: ignore[union-attr]

    async def concurrently() -> list[Any]:
        return await asyncio.gather(*(model.estimate_many_async([ms]) for ms in batch))

    threaded = model.batcher.threaded
    for in_thread in (False, True):
        model.batcher.threaded = in_thread
        calls = model.batcher.calls
        try:
            got = [timeless(out.to_json()) for (out,) in asyncio.run(concurrently())]
        finally:
            model.batcher.threaded = threaded
        assert got == want
        if not in_thread:  # on the loop, the four concurrent rows went in one inference
            assert model.batcher.calls == calls + 1


def test_batcher_stacks_what_arrives_while_it_runs() -> None:
    import asyncio
    import threading
    import time

    from service.batching import InferenceBatcher

    calls: list[int] = []
    first_started = threading.Event()

    def run(x: np.ndarray) -> tuple[np.ndarray, ...]:
        calls.append(len(x))
        first_started.set()
        time.sleep(0.05)  # the later requests arrive meanwhile
        return (x * 2, x + 1)

    batcher = InferenceBatcher(run, max_rows=4, threaded=True)

    async def main() -> list[tuple[np.ndarray, ...]]:
        first = asyncio.ensure_future(batcher.run(np.array([[0.0]])))
        await asyncio.get_running_loop().run_in_executor(None, first_started.wait)
        rest = [batcher.run(np.array([[float(k)], [k + 0.5]])) for k in range(1, 4)]
        return [await first, *await asyncio.gather(*rest)]

    outs = asyncio.run(main())
    assert calls == [1, 4, 2]  # alone, then stacked up to max_rows, then the rest
    for k, (double, plus) in enumerate(outs):
        x = np.array([[0.0]]) if k == 0 else np.array([[float(k)], [k + 0.5]])
        np.testing.assert_array_equal(double, x * 2)
        np.testing.assert_array_equal(plus, x + 1)


def test_loop_batcher_stacks_the_rows_of_one_burst() -> None:
    import asyncio

    from service.batching import InferenceBatcher

    calls: list[int] = []

    def run(x: np.ndarray) -> tuple[np.ndarray, ...]:
        calls.append(len(x))
        return (x * 2, x + 1)

    batcher = InferenceBatcher(run, max_rows=4)

    async def main() -> list[tuple[np.ndarray, ...]]:
        xs = [np.array([[float(k)], [k + 0.5]]) for k in range(3)]
        burst = await asyncio.gather(*(batcher.run(x) for x in xs))
        alone = await batcher.run(np.array([[9.0]]))  # an idle batcher: a call of its own
        return [*burst, alone]

    outs = asyncio.run(main())
    assert calls == [4, 2, 1]  # stacked up to max_rows, then the rest; then the lone row
    assert (batcher.calls, batcher.rows) == (3, 7)
    want = [np.array([[float(k)], [k + 0.5]]) for k in range(3)] + [np.array([[9.0]])]
    for x, (double, plus) in zip(want, outs, strict=True):
        np.testing.assert_array_equal(double, x * 2)
        np.testing.assert_array_equal(plus, x + 1)


def test_loop_batcher_waits_its_turns_only() -> None:
    import asyncio

    from service.batching import InferenceBatcher

    ran_at: list[int] = []
    turn = 0

    def run(x: np.ndarray) -> tuple[np.ndarray, ...]:
        ran_at.append(turn)
        return (x,)

    async def ticker() -> None:
        nonlocal turn
        for _ in range(10):
            turn += 1
            await asyncio.sleep(0)

    async def main(turns: int) -> None:
        nonlocal turn
        turn = 0
        tick = asyncio.ensure_future(ticker())
        await InferenceBatcher(run, turns=turns).run(np.zeros((1, 1)))
        await tick

    for turns in (1, 2, 3):
        asyncio.run(main(turns))
    assert ran_at == [1, 2, 3]
    with pytest.raises(ValueError, match="turns"):
        InferenceBatcher(run, turns=0)


@pytest.mark.parametrize("threaded", [False, True])
def test_batcher_hands_each_caller_the_error(threaded: bool) -> None:
    import asyncio

    from service.batching import InferenceBatcher

    def run(x: np.ndarray) -> tuple[np.ndarray, ...]:
        raise RuntimeError("onnxruntime says no")

    batcher = InferenceBatcher(run, threaded=threaded)

    async def main() -> None:
        results = await asyncio.gather(batcher.run(np.zeros((1, 2))),
                                       batcher.run(np.zeros((1, 2))), return_exceptions=True)
        assert all(isinstance(r, RuntimeError) and "says no" in str(r) for r in results)
        with pytest.raises(RuntimeError, match="says no"):  # and it still answers after
            await batcher.run(np.zeros((1, 2)))

    asyncio.run(main())
