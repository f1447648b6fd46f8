"""The image installs what `make run` installs, and serving never needs torch or training."""

from __future__ import annotations

import ast
import re
import shlex
import tomllib

from tests.conftest import ROOT


def pip_targets(command: str) -> list[str]:
    """The requirement arguments of a `pip install` command (options dropped)."""
    words = shlex.split(command)
    i = words.index("install")
    return [w for w in words[i + 1:] if not w.startswith("-")]


def dockerfile_pip_installs() -> list[list[str]]:
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        if line.startswith("RUN"):
            for part in line[3:].split("&&"):
                if re.search(r"\bpip install\b", part) and "--upgrade pip" not in part:
                    out.append(pip_targets(part))
    return out


def makefile_recipe(target: str) -> list[str]:
    lines = (ROOT / "Makefile").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"{target}:"))
    out = []
    for ln in lines[start + 1:]:
        if not ln.startswith("\t"):
            break
        out.append(ln.strip())
    return out


def test_image_installs_what_make_run_installs() -> None:
    recipe = makefile_recipe("$(VENV)/.installed-serve")
    (make_install,) = [c for c in recipe if "pip install" in c]
    # make run installs the checkout editable; the image installs the same project, no extras
    make_targets = [t for t in pip_targets(make_install) if t != "-e"]
    assert make_targets == ["."]
    assert "run: install-serve" in (ROOT / "Makefile").read_text()
    assert dockerfile_pip_installs() == [make_targets]


def test_image_basics() -> None:
    text = "\n".join(ln for ln in (ROOT / "Dockerfile").read_text().splitlines()
                     if not ln.lstrip().startswith("#"))
    assert text.count("FROM python:3.11-slim") == 2
    assert re.search(r"^USER (?!root)\w+", text, re.M)
    assert "HEALTHCHECK" in text and "/healthz" in text and "urllib" in text
    assert 'CMD ["dsse", "serve", "--host", "0.0.0.0"' in text
    assert "COPY models" in text
    assert "torch" not in text and "[train" not in text
    py = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    assert "3.11" in py
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert {".venv", ".git", "models/*/truth"} <= set(ignore)


def test_serving_dependencies_exclude_training() -> None:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=;\[ ]", d, maxsplit=1)[0].lower() for d in deps}
    assert {"fastapi", "uvicorn", "onnxruntime", "orjson", "prometheus-client"} <= names
    assert not names & {"torch", "onnx", "opendssdirect.py", "pandas", "dask"}


def test_service_never_imports_torch_or_training() -> None:
    for path in (ROOT / "service").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            mods: list[str] = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            for m in mods:
                top = m.split(".")[0]
                assert top not in ("torch", "training", "opendssdirect"), f"{path}: {m}"
