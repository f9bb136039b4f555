"""rats.run / plan / fit: the CLI's numbers, numpy surfaces on their grid, the GIL released."""

import json
import threading
import time

import numpy as np
import pytest

import rats
from conftest import run_cli

# Fields of metrics.json that time the run, or say where it ran.
TIMING = {"wall_s", "evaluations_per_s", "replan_ms", "adapter"}


def test_run_returns_metrics_surfaces_on_the_grid_and_shots(tiny):
    r = rats.run(tiny, seed=2, backend="cpu")
    m = r.metrics
    assert (m["scenario"], m["seed"], m["mode"], m["backend"]) == ("tiny", 2, "feedback", "cpu")
    assert 0.0 < m["iou"] <= 1.0
    g = r.grid
    assert (g.nx, g.ny) == (m["grid"]["nx"], m["grid"]["ny"])
    assert len(g.x_mm) == g.nx and g.x_mm[1] - g.x_mm[0] == pytest.approx(g.spacing_mm)
    for name in rats.SURFACES:
        a = r.surfaces[name]
        assert a.shape == (g.ny, g.nx) and a.dtype == np.float32, name
    # The objective lies below the initial surface inside the 2 × 2 mm well only.
    cut = (r.surfaces["initial"] - r.surfaces["objective"]) > 1e-3
    assert cut.sum() * g.spacing_mm**2 == pytest.approx(4.0, rel=0.15)
    # Shots came off the final surface: it is lower, by the removed volume.
    removed = float(np.sum(r.surfaces["initial"] - r.surfaces["final"])) * g.spacing_mm**2
    assert removed == pytest.approx(m["removed_volume_mm3"], rel=0.05)
    assert r.shots.shape == (m["shots"], 7)
    assert np.all((r.shots[:, 5] >= 0) & (r.shots[:, 5] <= 100)), "duty_pct"
    assert len(r.progress["iou"]) == len(r.progress["shot"]) > 0
    # The last row of the progress is the run's final state.
    assert r.progress["shot"][-1] == m["shots"]
    assert r.progress["iou"][-1] == pytest.approx(m["iou"], abs=1e-12)
    assert r.progress["removed_volume_mm3"][-1] == pytest.approx(m["removed_volume_mm3"], abs=1e-9)
    assert np.all((r.progress["predicted_iou"] >= 0) & (r.progress["predicted_iou"] <= 1))


def test_run_and_the_cli_give_identical_metrics(tiny, rats_bin, tmp_path):
    for mode, seed in [("feedback", 3), ("feedforward", 4)]:
        py = rats.run(tiny, seed=seed, mode=mode, backend="cpu").metrics
        out = tmp_path / f"{mode}{seed}"
        cli = run_cli(rats_bin, "run", tiny, "--seed", seed, "--mode", mode, "--backend", "cpu", "--json", "--out", out)
        cli = json.loads(cli.stdout)
        assert json.loads((out / "metrics.json").read_text())["iou"] == cli["iou"]
        keys = set(py) | set(cli)
        assert keys - TIMING, "metrics to compare"
        diff = {k: (py.get(k), cli.get(k)) for k in keys - TIMING if py.get(k) != cli.get(k)}
        assert not diff, f"{mode} seed {seed}: rats.run vs rats run differ in {diff}"


def test_a_scenario_object_and_its_name_run_the_same(tiny):
    s = rats.load_scenario(tiny)
    a = rats.run(s, seed=5, backend="cpu", ideal=True).metrics
    b = rats.run(str(tiny), seed=5, backend="cpu", ideal=True).metrics
    assert a["ideal"] is True
    assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}


def test_the_gil_is_released_while_the_engine_runs(tiny):
    # While rats.run works on another thread, this thread keeps running Python code: with
    # the GIL held for the whole call it could not tick at all until the call returned.
    ticks = []
    done = threading.Event()
    span = {}

    def work():
        span["start"] = time.perf_counter()
        rats.run(tiny, seed=1, backend="cpu")
        span["end"] = time.perf_counter()
        done.set()

    t = threading.Thread(target=work)
    t.start()
    while not done.is_set():
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    t.join()
    inside = [x for x in ticks if span["start"] + 0.05 < x < span["end"] - 0.05]
    assert span["end"] - span["start"] > 0.2, "the run is long enough to observe"
    assert len(inside) > 20, f"{len(inside)} ticks during a {span['end'] - span['start']:.2f} s run"


def test_plan_predicts_what_its_shots_remove(tiny):
    p = rats.plan(tiny, seed=1, backend="cpu", nodes=200)
    assert p["nodes"] >= 200 and p["shots"].shape[1] == 7 and len(p["shots"]) > 0
    g = p["grid"]
    z0 = rats.run(tiny, seed=1, backend="cpu", ideal=True).surfaces["initial"]
    removed = float(np.sum(z0 - p["predicted_surface"])) * g.spacing_mm**2
    assert removed == pytest.approx(p["predicted"]["removed_volume_mm3"], rel=1e-3)
    assert 0.0 < p["predicted"]["iou"] <= 1.0


def test_fit_recovers_a_synthetic_crater():
    pts = rats.synth_crater(7.0, a_mm_per_j=0.30, sigma_mm=0.50, p=4.0, pitch_mm=0.04, noise_mm=0.005, seed=3)
    assert pts.shape[1] == 3 and len(pts) > 1000
    f = rats.fit(pts, energy_j=7.0)
    assert f["energy_j"] == 7.0
    assert f["free"]["a_mm_per_j"] == pytest.approx(0.30, rel=0.05)
    assert f["free"]["sigma_mm"] == pytest.approx(0.50, rel=0.05)
    assert f["free"]["p"] == pytest.approx(4.0, rel=0.2)
    assert f["gaussian"]["p"] == 1.0
    assert f["gaussian"]["rmse_mm"] > f["free"]["rmse_mm"]
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        rats.fit(pts[:, :2], energy_j=7.0)


def test_bad_arguments_raise_value_errors(tiny):
    with pytest.raises(ValueError, match="feedforward"):
        rats.run(tiny, mode="open_loop")
    with pytest.raises(ValueError, match="auto, cpu or gpu"):
        rats.run(tiny, backend="cuda")


def test_plan_and_the_cli_plan_the_same_tree(tiny, rats_bin):
    py = rats.plan(tiny, seed=4, backend="cpu")
    cli = json.loads(run_cli(rats_bin, "plan", tiny, "--seed", 4, "--backend", "cpu", "--json").stdout)
    for k in ["scenario", "seed", "backend", "nodes", "evaluations", "root_cost_mm", "best_cost_mm", "predicted"]:
        assert py[k] == cli[k], k
    cols = rats.SHOT_COLUMNS
    np.testing.assert_array_equal(py["shots"], np.array([[s[c] for c in cols] for s in cli["shots"]]))
