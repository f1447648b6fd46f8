"""Estimate.to_json: every node, values to 10 significant digits, non-finite as null."""

from __future__ import annotations

import numpy as np

from grid.estimate import Estimate, _f
from grid.feeder import Feeder


def reference_voltages(e: Estimate) -> list[dict[str, object]]:
    """The node list written the plain way, one node at a time."""
    vm, va, sv, sa = e.vm_pu, e.va_deg, e.sigma_vm_pu, e.sigma_va_deg
    return [{"bus": b, "phase": p, "vm_pu": _f(vm[i]), "va_deg": _f(va[i]),
             "sigma_vm_pu": _f(sv[i]) if sv is not None else None,
             "sigma_va_deg": _f(sa[i]) if sa is not None else None}
            for i, (b, p) in enumerate(zip(e.feeder.node_bus, e.feeder.node_phase, strict=True))]


def test_voltages_match_the_plain_reading(ieee123: Feeder) -> None:
    rng = np.random.default_rng(1)
    n = ieee123.n_nodes
    v = (1 + 0.05 * rng.standard_normal(n)) * np.exp(1j * rng.uniform(-3, 3, n))
    for sigmas in (None, rng.random(n)):
        e = Estimate(feeder=ieee123, v_pu=v, method="wls", sigma_vm_pu=sigmas,
                     sigma_va_deg=None if sigmas is None else sigmas * 10)
        assert e.to_json()["voltages"] == reference_voltages(e)
    v[3] = np.nan
    s = rng.random(n)
    s[5] = np.inf
    e = Estimate(feeder=ieee123, v_pu=v, method="wls", sigma_vm_pu=s, sigma_va_deg=s)
    doc = e.to_json()["voltages"]
    assert doc == reference_voltages(e)
    assert doc[3]["vm_pu"] is None and doc[5]["sigma_vm_pu"] is None
    assert doc[0]["vm_pu"] == float(f"{abs(v[0]):.10g}")
