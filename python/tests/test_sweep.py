"""rats.sweep / summarize_sweep, and the Dask recipe of rats.cluster on a local cluster."""

import csv

import pytest

import rats
from conftest import need

SWEEP = """
scenario = "tiny.toml"
seeds = [1, 2]
modes = ["feedforward", "feedback"]
[grid]
"plant.debris_loss_per_shot" = [0.0, 0.08]
"""


@pytest.fixture()
def sweep_file(tiny, tmp_path):
    (tmp_path / "tiny.toml").write_text(tiny.read_text())
    p = tmp_path / "sweep.toml"
    p.write_text(SWEEP)
    return p


def test_sweep_runs_in_the_fixed_order(sweep_file):
    runs = rats.sweep_runs(sweep_file)
    assert [r["index"] for r in runs] == list(range(8))
    assert [r["seed"] for r in runs[:2]] == [1, 2]
    assert {r["mode"] for r in runs} == {"feedforward", "feedback"}
    assert runs[0]["fields"] == {"plant.debris_loss_per_shot": 0.0}


def test_a_sweep_runs_skips_what_is_done_and_summarises_against_the_field(sweep_file, tmp_path):
    out = tmp_path / "out"
    first = rats.sweep(sweep_file, out, runs=[0, 1, 2, 3], jobs=2, summarize=False)
    assert (first["runs_total"], first["selected"], first["ran"], first["skipped"]) == (8, 4, 4, 0)
    r = rats.sweep(sweep_file, out, jobs=2)
    assert (r["ran"], r["skipped"]) == (4, 4)
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert len(rows) == len(r["summary"]) == 4
    assert all(s["runs"] == 2 for s in r["summary"])
    plot = r["plot"]
    assert plot["x_field"] == "plant.debris_loss_per_shot"
    assert plot["x_title"].startswith("plant.debris_loss_per_shot (")
    assert plot["legend_title"] == "scenario tiny, 2 seeds per point"
    assert [p["metric"] for p in plot["panels"]] == ["iou", "overcut_pct", "undercut_pct"]
    iou = plot["panels"][0]
    assert sorted(s["label"] for s in iou["series"]) == ["feedback", "feedforward"]
    assert [p["x"] for p in iou["series"][0]["points"]] == [0.0, 0.08]
    # The plotted means are summary.csv's (IoU in %).
    by_config = {int(s["config"]): s for s in r["summary"]}
    for s in iou["series"]:
        for p in s["points"]:
            assert p["mean"] == pytest.approx(100 * by_config[p["config"]]["iou_mean"])
    assert (out / "summary_plot.json").is_file()
    assert r["summary_png"] is None or (out / "summary.png").is_file()


def test_a_bad_shard_or_run_index_is_refused(sweep_file, tmp_path):
    with pytest.raises(ValueError, match="shard"):
        rats.sweep(sweep_file, tmp_path / "o", shard=(3, 2))
    with pytest.raises(ValueError, match="index 99"):
        rats.sweep(sweep_file, tmp_path / "o", runs=[99])


def test_a_misspelt_sweep_field_is_a_scenario_error(tiny, tmp_path):
    (tmp_path / "tiny.toml").write_text(tiny.read_text())
    p = tmp_path / "bad.toml"
    p.write_text('scenario = "tiny.toml"\nseeds = [1]\n[grid]\n"plant.debris" = [0.1]\n')
    with pytest.raises(rats.ScenarioError) as e:
        rats.sweep_runs(p)
    assert "debris" in str(e.value) and "bad.toml" in str(e.value)


def test_the_dask_recipe_on_a_local_cluster_equals_a_local_sweep(sweep_file, tmp_path):
    distributed = need("dask.distributed")
    import rats.cluster

    local = rats.sweep(sweep_file, tmp_path / "local", jobs=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        with distributed.Client(c) as client:
            d = rats.cluster.sweep_on_dask(client, sweep_file, tmp_path / "dask", per_task=3, plot=False)
    assert [t["ran"] for t in d["tasks"]] == [3, 3, 2]
    strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith(("wall_s", "evaluations_per_s"))} for r in rows]
    assert strip(d["summary"]) == strip(local["summary"])


def test_batches_split_indices():
    import rats.cluster

    assert rats.cluster.batches(range(5), 2) == [[0, 1], [2, 3], [4]]
    with pytest.raises(ValueError):
        rats.cluster.batches([1], 0)
