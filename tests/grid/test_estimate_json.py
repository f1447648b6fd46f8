"""Estimate.to_json: every node, values to 10 significant digits, non-finite as null;
to_json_bytes is its orjson serialisation, byte for byte."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from grid.estimate import Estimate, WlsDiagnostics, _f, json_numbers, round_significant
from grid.feeder import Feeder


def reference_voltages(e: Estimate) -> list[dict[str, object]]:
    """The node list written the plain way, one node at a time."""
    vm, va, sv, sa = e.vm_pu, e.va_deg, e.sigma_vm_pu, e.sigma_va_deg
    return [{"bus": b, "phase": p, "vm_pu": _f(vm[i]), "va_deg": _f(va[i]),
             "sigma_vm_pu": _f(sv[i]) if sv is not None else None,
             "sigma_va_deg": _f(sa[i]) if sa is not None else None}
            for i, (b, p) in enumerate(zip(e.feeder.node_bus, e.feeder.node_phase, strict=True))]


def assert_close_to_reference(doc: list[dict[str, object]], ref: list[dict[str, object]]
                              ) -> None:
    """Same nodes, keys and nulls; numbers within 1e-9 relative (the rounding's own)."""
    assert len(doc) == len(ref)
    for got, want in zip(doc, ref, strict=True):
        assert got.keys() == want.keys()
        for k, w in want.items():
            g = got[k]
            if isinstance(w, float):
                assert isinstance(g, float) and math.isclose(g, w, rel_tol=1e-9), (k, g, w)
            else:
                assert g == w, (k, g, w)


def test_voltages_match_the_plain_reading(ieee123: Feeder) -> None:
    rng = np.random.default_rng(1)
    n = ieee123.n_nodes
    v = (1 + 0.05 * rng.standard_normal(n)) * np.exp(1j * rng.uniform(-3, 3, n))
    for sigmas in (None, rng.random(n)):
        e = Estimate(feeder=ieee123, v_pu=v, method="wls", sigma_vm_pu=sigmas,
                     sigma_va_deg=None if sigmas is None else sigmas * 10)
        assert_close_to_reference(e.to_json()["voltages"], reference_voltages(e))
    v[3] = np.nan
    s = rng.random(n)
    s[5] = np.inf
    e = Estimate(feeder=ieee123, v_pu=v, method="wls", sigma_vm_pu=s, sigma_va_deg=s)
    doc = e.to_json()["voltages"]
    assert_close_to_reference(doc, reference_voltages(e))
    assert doc[3]["vm_pu"] is None and doc[5]["sigma_vm_pu"] is None
    assert math.isclose(doc[0]["vm_pu"], float(f"{abs(v[0]):.10g}"), rel_tol=1e-9)


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e3, 1e-12, 1e-15, 1e9, 1e12, 1e40, 1e-200, 1e300])
def test_round_significant_is_the_per_number_rounding(scale: float) -> None:
    a = np.random.default_rng(2).standard_normal(5000) * scale
    got = round_significant(a)
    want = np.array([_f(x) for x in a])
    assert np.allclose(got, want, rtol=1e-9, atol=0)
    assert (got == want).mean() > 0.999  # ties moved by the scaling are rare


def test_round_significant_edge_values() -> None:
    a = np.array([0.0, -0.0, 1.0, 10.0, 9.99999999995, 1e22, 5e-324, 1.7e308, -1e-13,
                  np.nan, np.inf, -np.inf])
    got = round_significant(a)
    assert got[:9].tolist() == [_f(x) for x in a[:9]]
    assert math.copysign(1, got[1]) == -1  # -0.0 stays -0.0
    assert np.isnan(got[9:]).all()
    assert json_numbers(a)[9:] == [None, None, None]
    assert round_significant(np.zeros((2, 0))).shape == (2, 0)
    np.testing.assert_array_equal(round_significant(np.full((2, 3), 123.456789012345)),
                                  np.full((2, 3), 123.456789))


def test_to_json_bytes_is_orjson_of_to_json(ieee123: Feeder) -> None:
    rng = np.random.default_rng(3)
    n = ieee123.n_nodes
    v = (1 + 0.05 * rng.standard_normal(n)) * np.exp(1j * rng.uniform(-3, 3, n))
    diag = WlsDiagnostics(iterations=4, objective=25.5, chi2_threshold=58.6, chi2_passed=True,
                          degrees_of_freedom=40, largest_normalized_residual=2.5,
                          largest_residual_id="pmu-60-va", bad_data_removed=["x"])
    v_nan = v.copy()
    v_nan[7] = np.nan
    cases = [
        Estimate(feeder=ieee123, v_pu=v, method="p2n2", reason="P2N2 (requested)",
                 model={"arch": "p2n2", "version": "1", "sha256": "0" * 64, "scenario": "s"},
                 imputed=["load-S1a"], elapsed_ms=0.123456),
        Estimate(feeder=ieee123, v_pu=v, method="wls", sigma_vm_pu=rng.random(n) * 1e-3,
                 sigma_va_deg=rng.random(n) * 0.1, observable=True, wls=diag, reason="WLS"),
        Estimate(feeder=ieee123, v_pu=v_nan, method="wls", sigma_vm_pu=None,
                 sigma_va_deg=rng.random(n) * 1e-15, observable=False, reason='a "quoted" %s'),
    ]
    for e in cases:
        assert e.to_json_bytes() == orjson.dumps(e.to_json())


def test_recurring_sigmas_are_written_once_and_answers_stay_exact(ieee123: Feeder) -> None:
    rng = np.random.default_rng(5)
    n = ieee123.n_nodes
    sv, sa = rng.random(n) * 1e-3, rng.random(n) * 0.1
    sv[3] = np.nan  # a node without a sigma writes null
    for k in range(4):  # the calibrated sigmas of a network recur from the second answer on
        v = (1 + 0.05 * rng.standard_normal(n)) * np.exp(1j * rng.uniform(-3, 3, n))
        same = Estimate(feeder=ieee123, v_pu=v, method="p2n2", sigma_vm_pu=sv,
                        sigma_va_deg=sa, elapsed_ms=k)
        other = Estimate(feeder=ieee123, v_pu=v, method="p2n2", sigma_vm_pu=sv * (2 + k),
                         sigma_va_deg=sa, elapsed_ms=k)
        for e in (same, other):
            assert e.to_json_bytes() == orjson.dumps(e.to_json())
