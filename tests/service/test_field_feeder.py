"""A field feeder served: a snapshot with tap, capacitor and switch states, over HTTP."""

from __future__ import annotations

import pytest

from tests.feeders import write_field_feeder


@pytest.fixture(scope="module")
def field_client(tmp_path_factory, make_client):
    pytest.importorskip("opendssdirect", reason="the feeder is imported with OpenDSS")
    from training.opendss import import_feeder, write_feeder

    root = tmp_path_factory.mktemp("fieldmodels")
    path = write_field_feeder(tmp_path_factory.mktemp("fieldsrc"))
    write_feeder(import_feeder(path, ["sourcebus", "m1"], name="field"), root / "field")
    return make_client(models_dir=root), root / "field"


def test_snapshot_with_states_is_estimated_at_that_state(field_client):
    import opendssdirect as dss

    from grid.feeder import Feeder
    from grid.measurements import load_scenario, make_plan
    from training.opendss import PowerFlow

    client, folder = field_client
    f = Feeder.load(folder)
    st = f.state_with({"crega": 8, "ltc": -2, "c1": 0})
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.set_state(st)
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    v, vals, sig = pf.sample(plan, state=st)
    body = {"measurements": plan.snapshot_json(vals, sig)}
    assert {"tap_position", "capacitor_state", "switch_state"} <= {
        m["type"] for m in body["measurements"]}
    r = client.post("/v1/feeders/field/estimate", json=body)
    assert r.status_code == 200, r.text
    got = {(x["bus"], x["phase"]): x["vm_pu"] for x in r.json()["voltages"]}
    err = max(abs(got[(f.node_bus[i], f.node_phase[i])] - abs(v[i])) for i in range(f.n_nodes))
    assert err < 1e-6
    bad = {"measurements": [*body["measurements"][:-1],
                            {"id": "tap-x", "type": "tap_position", "element": "crega",
                             "tap": 99}]}
    r = client.post("/v1/feeders/field/estimate", json=bad)
    assert r.status_code == 422
    assert "tap 99 outside" in r.text
