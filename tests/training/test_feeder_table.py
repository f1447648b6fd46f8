"""The feeder table: a generated field feeder through import, simulate and WLS."""

from __future__ import annotations

from tests.feeders import write_field_feeder
from training.feeder_table import feeder_row, markdown, middle_bus


def test_a_field_feeder_goes_through(tmp_path):
    entry = write_field_feeder(tmp_path / "src")
    row = feeder_row("field", entry, None, tmp_path / "out", steps=4)
    assert row.nodes == row.opendss_nodes == 34
    assert row.regulators == 4 and row.capacitors == 1 and row.switches == 2
    assert row.loops == 1 and row.ders == 1
    assert row.steps == 4
    assert row.wls_max_dvm_pu < 1e-6 and row.wls_max_dva_deg < 1e-4
    assert row.pmu_buses[0] == "sourcebus" and len(row.pmu_buses) == 2
    table = markdown([row])
    assert table.count("\n") == 3 and "| field | 34 (34) |" in table
    assert (tmp_path / "out" / "field" / "feeder.json").is_file()


def test_middle_bus_is_halfway(tmp_path):
    from grid.feeder import Feeder
    from training.opendss import import_feeder

    f = Feeder(import_feeder(write_field_feeder(tmp_path), ["sourcebus"]))
    assert middle_bus(f) in f.bus_nodes and middle_bus(f) != f.source_bus
