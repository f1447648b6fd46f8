"""``dsse screenshot``: a PNG of the operator's page, from a real server and browser."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dsse.cli import app
from dsse.cmd_screenshot import chromium_path
from tests.conftest import MODEL_DIR, ROOT


def test_a_missing_snapshot_is_one_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["screenshot", "--snapshot", str(tmp_path / "none.json"),
                                 "--out", str(tmp_path / "x.png")])
    assert r.exit_code == 1
    assert "no snapshot at" in r.output and not (tmp_path / "x.png").exists()


def test_an_unknown_feeder_is_one_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["screenshot", "--feeder", "nope", "--out",
                                 str(tmp_path / "x.png")])
    assert r.exit_code == 1 and "no feeder folder" in r.output


@pytest.mark.slow
def test_the_screenshot_is_a_png_of_the_page(tmp_path: Path) -> None:
    pytest.importorskip("playwright.sync_api")
    if chromium_path() is None:
        pytest.fail("no Chromium at /usr/bin/chromium: `make install` installs it (apt)")
    if not (MODEL_DIR / "p2n2.onnx").is_file():
        pytest.skip("no trained model")
    out = tmp_path / "page.png"
    r = CliRunner().invoke(app, ["screenshot", "--models", str(ROOT / "models"), "--snapshot",
                                 str(ROOT / "examples" / "snapshot-scenario1.json"),
                                 "--out", str(out), "--width", "1200", "--height", "800"])
    assert r.exit_code == 0, r.output
    head = out.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", head[16:24])
    assert width == 1200 and height >= 800  # the full page: at least the viewport
