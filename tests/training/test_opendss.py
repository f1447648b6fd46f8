"""The shipped feeder against the reference, and the imported admittance model."""

from __future__ import annotations

import numpy as np
import opendssdirect as dss
import pytest

from grid.errors import FeederCompileError, FeederError
from grid.feeder import Feeder
from tests.conftest import FEEDER_DSS, MODEL_DIR
from training.opendss import PowerFlow, compile_feeder, import_feeder


def _node_vm() -> dict[str, float]:
    return dict(zip([n.lower() for n in dss.Circuit.AllNodeNames()],
                    dss.Circuit.AllBusMagPu(), strict=True))


def test_feeder_matches_reference_base_case(reference_dss):
    compile_feeder(reference_dss)
    for name in dss.Transformers.AllNames():
        if name.startswith("reg"):
            dss.Transformers.Name(name)
            for w in (1, 2):
                dss.Transformers.Wdg(w)
                dss.Transformers.Tap(1.0)
    dss.Text.Command("Set ControlMode=Off")
    dss.Solution.Solve()
    assert dss.Solution.Converged()
    ref = _node_vm()
    compile_feeder(FEEDER_DSS)
    ours = _node_vm()
    shared = sorted(set(ours) & set(ref))
    assert len(shared) == len(ours) == 247
    worst = max(abs(ours[k] - ref[k]) for k in shared)
    assert worst <= 1e-3, worst


def test_shipped_model_is_current():
    doc = import_feeder(FEEDER_DSS, ["149", "60"], name="ieee123")
    shipped = Feeder.load(MODEL_DIR)
    assert Feeder(doc).same_network(shipped)
    assert {b["name"]: b["nodes1"] for b in doc["branches"]} == {
        b["name"]: b["nodes1"] for b in shipped.data["branches"]}


def test_ybus_times_v_equals_injections(ieee123):
    pf = PowerFlow(ieee123)
    dss.Text.Command("Set Tolerance=1e-12")
    dss.Text.Command("Set MaxIterations=100")
    pf.solve()
    v, inj = pf.voltages_v(), pf.injections_a()
    rel = np.linalg.norm(ieee123.ybus_s @ v - inj) / np.linalg.norm(inj)
    assert rel <= 1e-8


def test_ieee123_counts(ieee123):
    assert ieee123.n_nodes == 247
    assert len(ieee123.loads) == 91
    assert len({ld.bus for ld in ieee123.loads}) == 85
    assert len(ieee123.zero_injection_buses) == 34
    assert ieee123.source_bus == "149"
    assert [p.bus for p in ieee123.pmus] == ["149", "60"]


def test_bad_inputs_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.dss"
    bad.write_text("Clear\nNew Circuit.x basekv=4.16 bus1=a\nNew Line.l1 bus1=a bus2=b "
                   "linecode=nosuchcode length=1\n")
    with pytest.raises(FeederCompileError):
        import_feeder(bad, ["a"])
    with pytest.raises(FeederCompileError, match="no such DSS file"):
        import_feeder(tmp_path / "missing.dss", ["a"])
    with pytest.raises(FeederError, match="PMU bus 999 does not exist"):
        import_feeder(FEEDER_DSS, ["149", "999"])
