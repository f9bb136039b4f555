"""The session log of `rats run --rig sim`: Foxglove channels read back with the Python
`mcap` reader, every message valid against its channel's JSON Schema."""

import base64
import json
import os

import pytest

from conftest import need, run_cli

mcap_reader = need("mcap.reader")
jsonschema = need("jsonschema")

FOXGLOVE = {
    "foxglove.FrameTransform",
    "foxglove.PoseInFrame",
    "foxglove.Grid",
    "foxglove.SceneUpdate",
    "foxglove.Log",
}


@pytest.fixture(scope="module")
def session(rats_bin, tmp_path_factory):
    d = tmp_path_factory.mktemp("session")
    log = d / "session.mcap"
    scenario = os.environ.get("RATS_FOXGLOVE_SCENARIO", "square_well")
    run_cli(rats_bin, "run", scenario, "--rig", "sim", "--backend", "cpu", "--out", d / "out", "--log", log)
    by_topic = {}
    with open(log, "rb") as f:
        reader = mcap_reader.make_reader(f)
        for schema, channel, message in reader.iter_messages():
            entry = by_topic.setdefault(channel.topic, {"schema": schema, "channel": channel, "messages": []})
            entry["messages"].append((message.log_time, json.loads(message.data)))
    return log, by_topic


def test_the_log_has_each_foxglove_channel_as_jsonschema_json(session):
    _, by_topic = session
    names = {e["schema"].name for e in by_topic.values() if e["schema"] is not None}
    assert FOXGLOVE <= names, names
    for e in by_topic.values():
        if e["schema"] is not None and e["schema"].name in FOXGLOVE:
            assert e["schema"].encoding == "jsonschema"
            assert e["channel"].message_encoding == "json"
            assert e["messages"], f"{e['channel'].topic}: no messages"
    # Today's JSON records are still there beside them.
    for topic in ["/shot", "/scan", "/pose", "/event"]:
        assert by_topic.get(topic, {}).get("messages"), topic


def test_every_foxglove_message_is_valid_against_its_schema(session):
    _, by_topic = session
    checked = 0
    for e in by_topic.values():
        s = e["schema"]
        if s is None or s.name not in FOXGLOVE:
            continue
        schema = json.loads(s.data)
        assert schema["title"] == s.name
        v = jsonschema.Draft7Validator(schema)
        for t, m in e["messages"]:
            errors = sorted(v.iter_errors(m), key=str)
            assert not errors, f"{e['channel'].topic}: {errors[0].message}"
            stamp = m.get("timestamp") or m["entities"][0]["timestamp"]
            assert stamp["sec"] * 10**9 + stamp["nsec"] == t, "timestamp = log time"
            checked += 1
    assert checked > 10


def test_the_frames_form_one_tree_from_base(session):
    _, by_topic = session
    tfs = [m for _, m in by_topic["/tf"]["messages"]]
    edges = {(m["parent_frame_id"], m["child_frame_id"]) for m in tfs}
    assert {("base", "tissue"), ("flange", "oct"), ("flange", "laser"), ("base", "flange")} <= edges
    for m in tfs:
        q = m["rotation"]
        assert abs(sum(q[k] ** 2 for k in "xyzw") - 1.0) < 1e-9
    # Metres: the flange is within a UR arm's reach of the base, not thousands of units off.
    flange = [m for m in tfs if m["child_frame_id"] == "flange"]
    assert len(flange) > 2
    assert all(sum(m["translation"][k] ** 2 for k in "xyz") ** 0.5 < 1.5 for m in flange)


def test_scans_are_grids_holding_every_cell_and_shots_draw_a_beam_and_a_crater(session):
    _, by_topic = session
    scans = [m for _, m in by_topic["/scan_grid"]["messages"]]
    records = [m for _, m in by_topic["/scan"]["messages"]]
    assert len(scans) == len(records) >= 2, "a grid for every scan record"
    for g, r in zip(scans, records):
        assert g["frame_id"] == "tissue" and g["column_count"] == r["grid"]["nx"]
        data = base64.b64decode(g["data"])
        assert len(data) == g["row_stride"] * r["grid"]["ny"]
        assert [f["name"] for f in g["fields"]] == ["z_mm"]
    shots = [m for _, m in by_topic["/shot_markers"]["messages"]]
    fired = [m for _, m in by_topic["/shot"]["messages"] if m.get("phase") == "fire"]
    assert len(shots) == len(fired) > 0
    ids = [m["entities"][0]["id"] for m in shots]
    assert len(set(ids)) == len(ids), "one entity per shot"
    e = shots[0]["entities"][0]
    assert len(e["arrows"]) == 1 and len(e["cylinders"]) == 1 and e["frame_id"] == "tissue"


def test_events_are_logs_and_the_cli_still_summarises_the_log(session, rats_bin):
    log, by_topic = session
    logs = [m for _, m in by_topic["/log"]["messages"]]
    events = by_topic["/event"]["messages"]
    assert len(logs) == len(events)
    assert {m["level"] for m in logs} <= {1, 2, 3, 4, 5}
    s = run_cli(rats_bin, "log", "summary", log).stdout
    assert "finished" in s and "outcome: ok" in s, s
