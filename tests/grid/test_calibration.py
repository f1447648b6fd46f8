"""Calibration math: split-conformal sigmas, missing-meter factors, the guard, combining."""

from __future__ import annotations

import numpy as np
import pytest

from grid.calibration import (
    Z_90,
    Calibration,
    conformal_quantile,
    coverage_share,
    fit_calibration,
    inverse_variance,
)


def test_conformal_quantile_is_the_finite_sample_rank() -> None:
    a = np.arange(1.0, 20.0)  # n = 19: ceil(20 * 0.9) = 18th smallest
    assert conformal_quantile(a) == 18.0
    assert conformal_quantile(np.arange(1.0, 5.0)) == 4.0  # ceil(5 * 0.9) = 5 > n: the largest
    cols = np.stack([a, 10 * a], axis=1)
    assert conformal_quantile(cols, axis=0).tolist() == [18.0, 180.0]


def test_sigmas_cover_ninety_percent_of_fresh_residuals_per_node() -> None:
    rng = np.random.default_rng(3)
    scale = np.array([1e-5, 1e-4, 3e-4, 1e-3])
    # heavy-tailed residuals: the conformal quantile needs no Gaussian assumption
    cal = fit_calibration(rng.standard_t(4, (4000, 4)) * scale,
                          rng.standard_t(4, (4000, 4)) * scale)
    pooled, per_node = coverage_share(rng.standard_t(4, (20000, 4)) * scale,
                                      cal.sigma_vm_pu, Z_90)
    assert 0.89 <= pooled <= 0.91
    assert np.all((per_node > 0.885) & (per_node < 0.915))
    assert np.allclose(cal.sigma_vm_pu / scale, cal.sigma_vm_pu[0] / scale[0], rtol=0.1)


def test_missing_meter_factors_grow_and_extrapolate() -> None:
    rng = np.random.default_rng(4)
    base = rng.normal(0, 1e-4, (3000, 5))
    missing = [(k, rng.normal(0, 1e-4 * (1 + 0.1 * k), (3000, 5)),
                rng.normal(0, 1e-3, (3000, 5))) for k in (1, 2, 3)]
    cal = fit_calibration(base, rng.normal(0, 1e-3, (3000, 5)), missing)
    assert cal.missing_scale_vm[0] == 1.0
    assert np.all(np.diff(cal.missing_scale_vm) >= 0)
    assert cal.missing_scale_vm[3] == pytest.approx(1.3, rel=0.05)
    f_vm, _ = cal.scale_for_missing(np.array([0, 3, 5]))
    slope = cal.missing_scale_vm[3] - cal.missing_scale_vm[2]
    assert f_vm[0] == 1.0 and f_vm[1] == cal.missing_scale_vm[3]
    assert f_vm[2] == pytest.approx(cal.missing_scale_vm[3] + 2 * slope)


def test_guard_measures_the_excess_in_training_standard_deviations() -> None:
    n = 3
    cal = Calibration(np.full(n, 1e-4), np.full(n, 1e-2), np.ones(1), np.ones(1),
                      lo=np.array([0.9, -1.0]), hi=np.array([1.1, 1.0]),
                      std=np.array([0.01, 0.5]), voltage=np.array([True, False]))
    x = np.array([[1.0, 0.0], [1.18, -2.0], [0.85, 1.2]])
    e = cal.excess(x)
    assert e[0].tolist() == [0.0, 0.0]
    assert e[1] == pytest.approx([8.0, 2.0])
    assert e[2] == pytest.approx([5.0, 0.4])


def test_manifest_round_trip_and_refusal() -> None:
    cal = fit_calibration(np.random.default_rng(0).normal(0, 1e-4, (100, 2)),
                          np.random.default_rng(1).normal(0, 1e-2, (100, 2)))
    inputs = [{"id": "v", "features": ["v_re_pu", "v_im_pu"], "min": [0.9, -0.1],
               "max": [1.1, 0.1], "std": [0.01, 0.01]}]
    doc = {"calibration": cal.to_json(), "inputs": inputs}
    back = Calibration.from_manifest(doc, 2)
    assert back is not None and np.allclose(back.sigma_vm_pu, cal.sigma_vm_pu)
    assert back.voltage.tolist() == [True, True]  # type: ignore[union-attr]
    assert Calibration.from_manifest({"inputs": inputs}, 2) is None
    with pytest.raises(ValueError, match="3 values"):
        Calibration.from_manifest(doc, 3)


def test_inverse_variance_prefers_the_precise_estimate() -> None:
    a, b = np.array([1.00, 1.00]), np.array([1.02, 1.00])
    x, s = inverse_variance(a, np.array([1e-4, 1e-3]), b, np.array([1e-3, 1e-3]))
    assert x[0] == pytest.approx(1.00 + 0.02 / 101)
    assert x[1] == pytest.approx(1.00)
    assert s[1] == pytest.approx(1e-3)  # fully correlated: no gain claimed
    assert 1e-4 <= s[0] <= 1e-3


def test_correlated_errors_give_the_worse_estimate_less_weight() -> None:
    """Least variance for correlated errors: checked against the weights' empirical optimum."""
    rng = np.random.default_rng(5)
    sa, sb, rho = 1e-3, 2e-3, 0.4
    z = rng.standard_normal((200_000, 2))
    ea = sa * z[:, 0]
    eb = sb * (rho * z[:, 0] + np.sqrt(1 - rho ** 2) * z[:, 1])
    x, _ = inverse_variance(ea, np.full_like(ea, sa), eb, np.full_like(eb, sb), rho)
    grid = np.linspace(0.0, 1.0, 101)
    best = grid[np.argmin([np.mean((w * ea + (1 - w) * eb) ** 2) for w in grid])]
    wa = (sb ** 2 - rho * sa * sb) / (sa ** 2 + sb ** 2 - 2 * rho * sa * sb)
    assert abs(best - wa) <= 0.02
    assert np.mean(x ** 2) <= np.mean(ea ** 2)
    # beyond sa / sb <= rho the worse estimate only adds its noise: weight zero
    y, s = inverse_variance(np.ones(1), np.array([1e-3]), np.zeros(1), np.array([4e-3]), 0.5)
    assert y[0] == 1.0 and s[0] == pytest.approx(1e-3)


def test_a_state_never_seen_in_training_is_out_of_range_at_once() -> None:
    """Discrete states are exact: one step beyond the range is out, a noisy input is not."""
    cal = fit_calibration(np.random.default_rng(0).normal(0, 1e-4, (100, 2)),
                          np.random.default_rng(1).normal(0, 1e-2, (100, 2)))
    inputs = [{"id": "p", "type": "power", "features": ["p_kw", "q_kvar"], "min": [0.0, 0.0],
               "max": [10.0, 5.0], "std": [2.0, 1.0]},
              {"id": "sw", "type": "switch_state", "features": ["closed"], "min": [1.0],
               "max": [1.0], "std": [1.0]},
              {"id": "tap", "type": "tap_position", "features": ["tap"], "min": [-3.0],
               "max": [5.0], "std": [2.0]}]
    back = Calibration.from_manifest({"calibration": cal.to_json(), "inputs": inputs}, 2)
    assert back is not None and back.state.tolist() == [False, False, True, True]  # type: ignore[union-attr]
    assert back.margins().tolist() == [3.0, 3.0, 0.0, 0.0]
    x = np.array([[12.0, 5.0, 1.0, 5.0],    # power 1 std beyond: inside the margin
                  [10.0, 5.0, 0.0, 5.0],    # the switch open: never seen
                  [10.0, 5.0, 1.0, 6.0],    # one tap step beyond the range
                  [30.0, 5.0, 1.0, -3.0]])  # power 10 std beyond
    excess, out = back.outside(x)
    assert out.tolist() == [[False, False, False, False], [False, False, True, False],
                            [False, False, False, True], [True, False, False, False]]
    assert excess[1, 2] == pytest.approx(1.0) and excess[2, 3] == pytest.approx(0.5)
