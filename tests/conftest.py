"""Shared fixtures: the shipped IEEE 123 model and the reference feeder."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL_DIR = ROOT / "models" / "ieee123"
FEEDER_DSS = ROOT / "feeders" / "ieee123" / "master.dss"
REFERENCE = ROOT.parent / "shared" / "feeders" / "ieee123-reference" / "IEEE123Master.dss"


@pytest.fixture(scope="session")
def ieee123():
    from grid.feeder import Feeder

    return Feeder.load(MODEL_DIR)


@pytest.fixture(scope="session")
def reference_dss() -> Path:
    if not REFERENCE.is_file():
        pytest.skip(f"reference feeder not found at {REFERENCE} (../shared is absent)")
    return REFERENCE
