"""The rerun recording read back with rerun's own reader (rerun-sdk): the constraint layers
agree with the run folder's metrics.json."""

import json
import os
import subprocess

import pytest
from conftest import need
from test_metrics_schema import SPHERE

rrx = need("rerun.experimental")


def test_the_recording_carries_the_clearance_and_the_violated_cells(rats_bin, tiny, tmp_path):
    sc = tmp_path / "sphere.toml"
    sc.write_text(tiny.read_text().replace('name = "tiny"', 'name = "tiny_sphere"') + SPHERE)
    rrd, out = tmp_path / "run.rrd", tmp_path / "out"
    args = ["run", sc, "--seed", 1, "--backend", "cpu", "--out", out, "--rerun", rrd, "--mode", "feedforward"]
    args += ["--set", "constraint.plant_allowance=false", "--set", "plant.energy_scale=1.6"]
    r = subprocess.run([str(rats_bin), *map(str, args)], capture_output=True, text=True)
    if "--features rerun" in r.stderr and os.environ.get("RATS_REQUIRE_PY_DEPS") != "1":
        pytest.skip(f"{rats_bin} was built without the `rerun` feature (cargo build --features rerun)")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["true_constraint_violations"] > 0, "the run was made to cross the constraint"
    clearance, violated = {}, {}
    for chunk in rrx.RrdReader(str(rrd)).stream():
        b = chunk.to_record_batch()
        if chunk.entity_path == "/metrics/min_clearance_mm":
            for shot, v in zip(b.column("shot").to_pylist(), b.column("Scalars:scalars").to_pylist()):
                clearance[shot] = v[0]
        elif chunk.entity_path == "/tissue/violations":
            for shot, p in zip(b.column("shot").to_pylist(), b.column("Points3D:positions").to_pylist()):
                violated[shot] = p
    last = m["shots"]
    assert sorted(clearance) == list(range(1, last + 1)), "one clearance per shot"
    assert clearance[last] == m["min_clearance_mm"]
    assert len(violated[last]) == m["true_constraint_violations"]
    # The layer clears itself while nothing is crossed: the counts follow the clearance's sign.
    for shot, v in clearance.items():
        assert (v < 0) == (len(violated[shot]) > 0), f"shot {shot}: clearance {v}, {len(violated[shot])} cells"
