"""Shared fixtures: the repository, the `rats` CLI binary the Rust tests built, and small
scenarios that run in seconds in a debug build."""

import os
import pathlib
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]

# A 4 × 4 mm patch with a 2 × 2 × 1 mm well and small trees: a closed-loop run takes a
# few seconds in a debug build.
TINY = """
name = "tiny"
[grid]
size_mm = [4.0, 4.0]
[objective]
kind = "rect_well"
size_mm = [2.0, 2.0]
depth_mm = 1.0
[planner]
nodes = 300
horizon = 30
[run]
max_shots = 20
"""


@pytest.fixture(scope="session")
def repo() -> pathlib.Path:
    return REPO


@pytest.fixture(scope="session")
def rats_bin() -> pathlib.Path:
    """The `rats` binary: $RATS_BIN, else target/debug/rats (what `cargo test` builds).
    Missing, the test fails and says how to build it."""
    p = pathlib.Path(os.environ.get("RATS_BIN", REPO / "target" / "debug" / "rats"))
    if not p.is_file():
        pytest.fail(f"{p}: no rats binary; run `cargo build` in {REPO} or set RATS_BIN")
    return p


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> pathlib.Path:
    p = tmp_path_factory.mktemp("scenarios") / "tiny.toml"
    p.write_text(TINY)
    return p


def run_cli(rats_bin, *args, cwd=None) -> subprocess.CompletedProcess:
    r = subprocess.run([str(rats_bin), *map(str, args)], capture_output=True, text=True, cwd=cwd)
    assert r.returncode == 0, f"rats {' '.join(map(str, args))}: {r.stderr}"
    return r


def need(module: str):
    """Imports an optional test dependency (mcap, jsonschema, dask.distributed). Absent, the
    test is skipped with the reason printed (`pytest -rs`) — unless RATS_REQUIRE_PY_DEPS=1
    (CI sets it, having installed them all), where an absent one fails the test."""
    import importlib

    if os.environ.get("RATS_REQUIRE_PY_DEPS") == "1":
        return importlib.import_module(module)
    return pytest.importorskip(module, reason=f"{module} is not installed: pip install -r python/requirements-test.txt")
