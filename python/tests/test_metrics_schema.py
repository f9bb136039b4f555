"""metrics.json against its JSON Schema (engine/schema/metrics.schema.json): the files the
CLI writes, with and without a structure, and the Python package's metrics."""

import json

import numpy as np
import rats
from conftest import need, run_cli

jsonschema = need("jsonschema")

SPHERE = """
[[structures]]
kind = "sphere"
center_mm = [0.0, 0.0]
radius_mm = 0.8
top_below_surface_mm = 0.6
"""


def validator(repo):
    schema = json.loads((repo / "engine" / "schema" / "metrics.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_every_metrics_json_the_cli_writes_follows_its_schema(repo, rats_bin, tiny, tmp_path):
    v = validator(repo)
    with_sphere = tmp_path / "sphere.toml"
    with_sphere.write_text(tiny.read_text().replace('name = "tiny"', 'name = "tiny_sphere"') + SPHERE)
    for scenario, mode in [(tiny, "feedback"), (tiny, "feedforward"), (with_sphere, "feedback")]:
        out = tmp_path / f"{scenario.stem}-{mode}"
        run_cli(rats_bin, "run", scenario, "--seed", 1, "--mode", mode, "--backend", "cpu", "--out", out)
        m = json.loads((out / "metrics.json").read_text())
        errors = [f"{'/'.join(map(str, e.path))}: {e.message}" for e in v.iter_errors(m)]
        assert not errors, f"{scenario.stem} {mode}: {errors}"
        assert m["evaluations"] > 0, f"{scenario.stem} {mode}: the trees evaluated nothing"
        assert m["rejected_share"] == m["rejected_candidates"] / m["evaluations"], f"{scenario.stem} {mode}"
        if scenario == with_sphere:
            assert m["rejected_share"] > 0, "the sphere run rejected nothing: the share went untested"


WIDE = """
name = "wide"
[grid]
size_mm = [8.0, 6.0]
[objective]
kind = "rect_well"
size_mm = [6.0, 4.0]
depth_mm = 0.3
[planner]
nodes = 200
[run]
max_shots = 4
rescan_every = 2
"""


def test_a_run_from_the_camera_stage_follows_the_schema_with_its_oct_fields(repo, rats_bin, tmp_path):
    """`--rig sim --start camera`: 2 × 2 stitched OCT fields, `oct_fields` filled in."""
    sc = tmp_path / "wide.toml"
    sc.write_text(WIDE)
    out = tmp_path / "wide-camera"
    run_cli(rats_bin, "run", sc, "--rig", "sim", "--start", "camera", "--oct-field-mm", 4, "--backend", "cpu", "--out", out)
    m = json.loads((out / "metrics.json").read_text())
    errors = [f"{'/'.join(map(str, e.path))}: {e.message}" for e in validator(repo).iter_errors(m)]
    assert not errors, errors
    f = m["oct_fields"]
    assert f["fields"] == 4 and f["scans"] >= 2, f
    assert f["seam_rms_vs_truth_mm"]["first_scan"] < 0.05, f
    assert f["interior_rms_vs_truth_mm"]["median"] is not None, f


def test_the_python_packages_metrics_follow_the_schema_too(repo, tiny):
    m = rats.run(tiny, seed=2, backend="cpu").metrics
    errors = [e.message for e in validator(repo).iter_errors(m)]
    assert not errors, errors
    # A field the schema does not know is an error: the schema is closed.
    assert list(validator(repo).iter_errors({**m, "not_a_metric": 1}))


def test_min_clearance_is_the_smallest_final_minus_constraint(rats_bin, tiny, tmp_path):
    """`min_clearance_mm` against numpy on the run folder's own arrays: a run that keeps
    clear of a structure, one made to cross it, and one without a structure (null)."""
    with_sphere = tmp_path / "sphere.toml"
    with_sphere.write_text(tiny.read_text().replace('name = "tiny"', 'name = "tiny_sphere"') + SPHERE)
    crossing = ["--mode", "feedforward", "--set", "constraint.plant_allowance=false", "--set", "plant.energy_scale=1.6"]
    seen_negative = False
    for name, scenario, extra in [("clear", with_sphere, []), ("crossed", with_sphere, crossing), ("none", tiny, [])]:
        out = tmp_path / name
        run_cli(rats_bin, "run", scenario, "--seed", 1, "--backend", "cpu", "--out", out, *extra)
        m = json.loads((out / "metrics.json").read_text())
        final = np.load(out / "final_surface.npy").astype(np.float64)
        c = np.load(out / "constraint.npy").astype(np.float64)
        plan = np.load(out / "plan_constraint.npy").astype(np.float64)
        has = np.isfinite(c)
        if not has.any():
            assert m["min_clearance_mm"] is None, name
            continue
        clearance = float((final[has] - c[has]).min())
        assert m["min_clearance_mm"] == clearance, name
        assert (m["min_clearance_mm"] < 0) == (m["true_constraint_violations"] > 0), name
        assert m["true_constraint_violations"] == int((final < c).sum()), name
        both = has & np.isfinite(plan)
        assert m["plan_constraint_above_true_mm"] == float((plan[both] - c[both]).min()), name
        assert m["plan_constraint_uncovered_cells"] == int((has & ~np.isfinite(plan)).sum()), name
        seen_negative |= clearance < 0
    assert seen_negative, "the crossing run must cross, or the negative case goes untested"
