"""The extension's dependencies get the same features when maturin builds `rats-python`
alone as in the workspace's test build (`cargo test --workspace --all-features`), so the
Python build in CI reuses what the Rust tests compiled instead of compiling the engine's
dependency tree a second time (the alignment lines of python/Cargo.toml)."""

import re
import shutil
import subprocess

from conftest import REPO

LINE = re.compile(r"(\S+) (v\S+)(?: \(.*?\))?(?: \(proc-macro\))? \[(.*)\]")


def features(*args):
    cargo = shutil.which("cargo")
    assert cargo, "cargo is not on PATH"
    out = subprocess.run(
        [cargo, "tree", "--locked", "--prefix", "none", "-f", "{p} [{f}]", *args],
        cwd=REPO, capture_output=True, text=True, check=True,
    ).stdout
    got = {}
    for line in out.splitlines():
        m = LINE.match(line.strip())
        if m:
            got.setdefault((m[1], m[2]), set()).update(f for f in m[3].split(",") if f)
    return got


def test_every_shared_crate_has_the_workspace_features_in_the_python_build():
    alone = features("-p", "rats-python", "-e", "normal,build,features")
    workspace = features("--workspace", "--all-features", "-e", "normal,build,dev,features")
    assert ("pyo3", next(v for (n, v) in alone if n == "pyo3")) in alone
    missing = {f"{n} {v}": sorted(workspace[(n, v)] - f) for (n, v), f in alone.items() if workspace.get((n, v), f) - f}
    assert not missing, f"add these features to python/Cargo.toml's alignment lines: {missing}"
