"""metrics.json against its JSON Schema (engine/schema/metrics.schema.json): the files the
CLI writes, with and without a structure, and the Python package's metrics."""

import json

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


def test_the_python_packages_metrics_follow_the_schema_too(repo, tiny):
    m = rats.run(tiny, seed=2, backend="cpu").metrics
    errors = [e.message for e in validator(repo).iter_errors(m)]
    assert not errors, errors
    # A field the schema does not know is an error: the schema is closed.
    assert list(validator(repo).iter_errors({**m, "not_a_metric": 1}))
