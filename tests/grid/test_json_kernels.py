"""The compiled node-list writer writes every number as orjson writes it rounded."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from grid import _json_kernels
from grid.estimate import Estimate, round_significant, warm_json
from grid.feeder import Feeder


def written(values: np.ndarray) -> list[bytes]:
    """Each value's text from the compiled writer (as the sigma of a node's tail)."""
    n = len(values)
    out = np.empty(n * (2 * _json_kernels.NUMBER_MAX_BYTES + 32), dtype=np.uint8)
    tail_end = np.empty(n, dtype=np.int64)
    size = _json_kernels.write_sigma_tails(values, np.zeros(n), out, tail_end)
    assert size > 0
    text = out[:size].tobytes()
    starts = np.concatenate([[0], tail_end[:-1]])
    prefix = len(b',"sigma_vm_pu":')
    return [text[s + prefix:e].split(b",")[0] for s, e in zip(starts, tail_end, strict=True)]


def orjsons(values: np.ndarray) -> list[bytes]:
    """Each value's text in orjson's JSON of the rounded array."""
    rounded = round_significant(values)
    return orjson.dumps(rounded, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1].split(b",")


@pytest.mark.parametrize("decade", range(-13, 10))
def test_every_decade_is_written_as_orjson_writes_it(decade: int) -> None:
    rng = np.random.default_rng(decade + 100)
    p = 10.0 ** decade
    values = np.concatenate([
        rng.uniform(1, 10, 3000) * p,  # ten significant digits
        np.round(rng.uniform(1, 10, 1000), rng.integers(0, 10)) * p,  # trailing zeros
        [p, np.nextafter(p, 0), np.nextafter(p, 2 * p), 9.9999999995 * p,
         9.99999999949 * p, 9.99999999951 * p, 1.00000000005 * p, 1.00000000015 * p],
    ])
    values = values[(values >= 1e-13) & (values < 1e10)]
    values = np.concatenate([values, -values])
    assert written(values) == orjsons(values)


def test_zeros_and_non_finite_numbers() -> None:
    values = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1.0, -1.0])
    assert written(values) == [b"0.0", b"-0.0", b"null", b"null", b"null", b"1.0", b"-1.0"]
    assert written(values) == orjsons(values)


@pytest.mark.parametrize("value", [1e-14, 9.9e-14, -5e-20, 1e10, 3.5e15, -1e300])
def test_a_number_beyond_the_written_range_is_left_to_the_general_way(value: float) -> None:
    out = np.empty(200, dtype=np.uint8)
    assert _json_kernels.write_sigma_tails(np.array([1.0, value]), np.zeros(2), out,
                                           np.empty(2, dtype=np.int64)) == -1
    heads = np.frombuffer(b'{"vm_pu":,{"vm_pu":', dtype=np.uint8)
    tails = np.frombuffer(b"}}", dtype=np.uint8)
    ends = np.array([1, 2])
    got = _json_kernels.write_node_list(heads, np.array([9, 19]), np.array([1.0, value]),
                                        np.zeros(2), tails, ends)
    assert got.size == 0
    ok = _json_kernels.write_node_list(heads, np.array([9, 19]), np.array([1.0, 2.5]),
                                       np.zeros(2), tails, ends)
    assert ok.tobytes() == b'{"vm_pu":1.0,"va_deg":0.0},{"vm_pu":2.5,"va_deg":0.0}'


def test_warming_a_feeder_leaves_its_answers_as_they_are(ieee123: Feeder) -> None:
    rng = np.random.default_rng(7)
    n = ieee123.n_nodes
    est = Estimate(feeder=ieee123, v_pu=None, method="p2n2",  # type: ignore[arg-type]
                   polar=(1 + 0.05 * rng.standard_normal(n), rng.uniform(-150, 150, n)),
                   sigma_vm_pu=rng.random(n) * 1e-3, sigma_va_deg=rng.random(n))
    before = est.to_json_bytes()
    warm_json(ieee123)
    assert est.to_json_bytes() == before == orjson.dumps(est.to_json())
