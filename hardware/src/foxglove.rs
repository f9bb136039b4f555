//! The session log's Foxglove channels: the schemas (JSON Schema, written here from
//! Foxglove's published field lists) and pure builders of their messages, so Foxglove
//! draws a session as it is — frames, scans, shots and events — beside the JSON records.
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/tf` | `foxglove.FrameTransform` | `base → tissue`, `flange → oct`, `flange → laser` at session start; `base → flange` at every settled pose |
//! | `/flange_pose` | `foxglove.PoseInFrame` | the settled flange pose in `base` |
//! | `/scan_grid` | `foxglove.Grid` | each scan's heightfield in `tissue` (one `z_mm` FLOAT32 field) |
//! | `/shot_markers` | `foxglove.SceneUpdate` | each shot at fire: the beam (arrow into the aim point) and the nominal crater (disk) |
//! | `/log` | `foxglove.Log` | every `/event` record |
//!
//! Foxglove's conventions, unlike the rest of the log: metres (the rig's frames are in
//! mm), quaternions `{x, y, z, w}`, times `{sec, nsec}`, enums as integers, bytes as
//! standard base64. Frame names: `base` (the robot's base), `flange` (the tool flange,
//! `ee` in `rig.toml`), `tissue`, `oct`, `laser` — `parent → child` is the child's pose
//! in the parent (`parent_from_child`).

use base64::Engine as _;
use glam::{DAffine3, DQuat, DVec3};
use rats_engine::model::heightfield::Heightfield;
use rats_engine::model::shot::Shot;
use serde_json::{json, Value};

/// The Foxglove channels: `(topic, schema name)`.
pub const CHANNELS: [(&str, &str); 5] = [
    ("/tf", "foxglove.FrameTransform"),
    ("/flange_pose", "foxglove.PoseInFrame"),
    ("/scan_grid", "foxglove.Grid"),
    ("/shot_markers", "foxglove.SceneUpdate"),
    ("/log", "foxglove.Log"),
];

/// `foxglove.Log` levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum LogLevel {
    /// DEBUG.
    Debug = 1,
    /// INFO.
    Info = 2,
    /// WARNING.
    Warning = 3,
    /// ERROR.
    Error = 4,
}

/// `foxglove.Grid`'s NumericType of a 32-bit float.
const NUMERIC_FLOAT32: u8 = 7;
/// Length of a shot's beam arrow (mm): from 3 mm above the aim point to it.
pub const BEAM_ARROW_MM: f64 = 3.0;
/// Thickness of a crater disk (mm).
const CRATER_DISK_MM: f64 = 0.02;

fn mm(v: f64) -> f64 {
    v / 1000.0
}

// ---- schemas -------------------------------------------------------------------------

fn object(title: &str, props: Value) -> Value {
    let required: Vec<String> = props
        .as_object()
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default();
    json!({"title": title, "type": "object", "properties": props, "required": required})
}

fn number() -> Value {
    json!({"type": "number"})
}

fn uint() -> Value {
    json!({"type": "integer", "minimum": 0})
}

fn time_schema() -> Value {
    object(
        "time",
        json!({"sec": uint(), "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}),
    )
}

fn duration_schema() -> Value {
    object(
        "duration",
        json!({"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}),
    )
}

fn vector3() -> Value {
    object("foxglove.Vector3", json!({"x": number(), "y": number(), "z": number()}))
}

fn point3() -> Value {
    object("foxglove.Point3", json!({"x": number(), "y": number(), "z": number()}))
}

fn quaternion() -> Value {
    object(
        "foxglove.Quaternion",
        json!({"x": number(), "y": number(), "z": number(), "w": number()}),
    )
}

fn pose() -> Value {
    object(
        "foxglove.Pose",
        json!({"position": vector3(), "orientation": quaternion()}),
    )
}

fn color() -> Value {
    let c = json!({"type": "number", "minimum": 0, "maximum": 1});
    object("foxglove.Color", json!({"r": c, "g": c, "b": c, "a": c}))
}

fn array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}

fn enumeration(values: &[(&str, u8)]) -> Value {
    let one: Vec<Value> = values.iter().map(|(t, c)| json!({"title": t, "const": c})).collect();
    json!({"type": "integer", "oneOf": one})
}

fn bytes() -> Value {
    json!({"type": "string", "contentEncoding": "base64"})
}

fn top(name: &str, description: &str, props: Value) -> Value {
    let mut s = object(name, props);
    s["description"] = json!(description);
    s["$comment"] = json!("Written for the RATS session log from Foxglove's published schema field list");
    s
}

/// The JSON Schema of one Foxglove message type this log writes, by schema name.
pub fn schema(name: &str) -> Option<Value> {
    let s = match name {
        "foxglove.FrameTransform" => top(
            name,
            "A transform between two reference frames in 3D space",
            json!({
                "timestamp": time_schema(),
                "parent_frame_id": {"type": "string"},
                "child_frame_id": {"type": "string"},
                "translation": vector3(),
                "rotation": quaternion(),
            }),
        ),
        "foxglove.PoseInFrame" => top(
            name,
            "A timestamped pose for an object or reference frame in 3D space",
            json!({"timestamp": time_schema(), "frame_id": {"type": "string"}, "pose": pose()}),
        ),
        "foxglove.Grid" => top(
            name,
            "A 2D grid of data",
            json!({
                "timestamp": time_schema(),
                "frame_id": {"type": "string"},
                "pose": pose(),
                "column_count": uint(),
                "cell_size": object("foxglove.Vector2", json!({"x": number(), "y": number()})),
                "row_stride": uint(),
                "cell_stride": uint(),
                "fields": array(object("foxglove.PackedElementField", json!({
                    "name": {"type": "string"},
                    "offset": uint(),
                    "type": enumeration(&[("UNKNOWN", 0), ("UINT8", 1), ("INT8", 2), ("UINT16", 3), ("INT16", 4),
                                          ("UINT32", 5), ("INT32", 6), ("FLOAT32", 7), ("FLOAT64", 8)]),
                }))),
                "data": bytes(),
            }),
        ),
        "foxglove.Log" => top(
            name,
            "A log message",
            json!({
                "timestamp": time_schema(),
                "level": enumeration(&[("UNKNOWN", 0), ("DEBUG", 1), ("INFO", 2), ("WARNING", 3), ("ERROR", 4), ("FATAL", 5)]),
                "message": {"type": "string"},
                "name": {"type": "string"},
                "file": {"type": "string"},
                "line": uint(),
            }),
        ),
        "foxglove.SceneUpdate" => top(
            name,
            "An update to the entities displayed in a 3D scene",
            json!({
                "deletions": array(object("foxglove.SceneEntityDeletion", json!({
                    "timestamp": time_schema(),
                    "type": enumeration(&[("MATCHING_ID", 0), ("ALL", 1)]),
                    "id": {"type": "string"},
                }))),
                "entities": array(scene_entity_schema()),
            }),
        ),
        _ => return None,
    };
    Some(s)
}

fn scene_entity_schema() -> Value {
    object(
        "foxglove.SceneEntity",
        json!({
            "timestamp": time_schema(),
            "frame_id": {"type": "string"},
            "id": {"type": "string"},
            "lifetime": duration_schema(),
            "frame_locked": {"type": "boolean"},
            "metadata": array(object("foxglove.KeyValuePair", json!({"key": {"type": "string"}, "value": {"type": "string"}}))),
            "arrows": array(object("foxglove.ArrowPrimitive", json!({
                "pose": pose(), "shaft_length": number(), "shaft_diameter": number(),
                "head_length": number(), "head_diameter": number(), "color": color(),
            }))),
            "cubes": array(object("foxglove.CubePrimitive", json!({"pose": pose(), "size": vector3(), "color": color()}))),
            "spheres": array(object("foxglove.SpherePrimitive", json!({"pose": pose(), "size": vector3(), "color": color()}))),
            "cylinders": array(object("foxglove.CylinderPrimitive", json!({
                "pose": pose(), "size": vector3(), "bottom_scale": number(), "top_scale": number(), "color": color(),
            }))),
            "lines": array(object("foxglove.LinePrimitive", json!({
                "type": enumeration(&[("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)]),
                "pose": pose(), "thickness": number(), "scale_invariant": {"type": "boolean"},
                "points": array(point3()), "color": color(), "colors": array(color()), "indices": array(uint()),
            }))),
            "triangles": array(object("foxglove.TriangleListPrimitive", json!({
                "pose": pose(), "points": array(point3()), "color": color(), "colors": array(color()), "indices": array(uint()),
            }))),
            "texts": array(object("foxglove.TextPrimitive", json!({
                "pose": pose(), "billboard": {"type": "boolean"}, "font_size": number(),
                "scale_invariant": {"type": "boolean"}, "color": color(), "text": {"type": "string"},
            }))),
            "models": array(object("foxglove.ModelPrimitive", json!({
                "pose": pose(), "scale": vector3(), "color": color(), "override_color": {"type": "boolean"},
                "url": {"type": "string"}, "media_type": {"type": "string"}, "data": bytes(),
            }))),
        }),
    )
}

// ---- messages ------------------------------------------------------------------------

/// A time `{sec, nsec}` from nanoseconds since the epoch.
pub fn time(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

fn vec3_m(v: DVec3) -> Value {
    json!({"x": mm(v.x), "y": mm(v.y), "z": mm(v.z)})
}

fn quat(q: DQuat) -> Value {
    let q = q.normalize();
    json!({"x": q.x, "y": q.y, "z": q.z, "w": q.w})
}

fn pose_m(a: &DAffine3) -> Value {
    json!({"position": vec3_m(a.translation), "orientation": quat(DQuat::from_mat3(&a.matrix3))})
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

/// `foxglove.FrameTransform`: `child`'s pose in `parent` (`parent_from_child`, mm).
pub fn frame_transform(t_ns: u64, parent: &str, child: &str, parent_from_child_mm: &DAffine3) -> Value {
    json!({
        "timestamp": time(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": vec3_m(parent_from_child_mm.translation),
        "rotation": quat(DQuat::from_mat3(&parent_from_child_mm.matrix3)),
    })
}

/// `foxglove.PoseInFrame`: a pose (mm) in `frame`.
pub fn pose_in_frame(t_ns: u64, frame: &str, pose_mm: &DAffine3) -> Value {
    json!({"timestamp": time(t_ns), "frame_id": frame, "pose": pose_m(pose_mm)})
}

/// `foxglove.Grid` of a heightfield in `frame`: one FLOAT32 field `z_mm` per cell, rows
/// along y, the grid's pose at the corner of its first cell.
pub fn grid(t_ns: u64, frame: &str, hf: &Heightfield) -> Value {
    let g = hf.grid;
    let h = 0.5 * g.spacing_mm;
    let corner = DAffine3::from_translation(DVec3::new(g.origin_mm[0] - h, g.origin_mm[1] - h, 0.0));
    let data: Vec<u8> = hf.z_mm.iter().flat_map(|z| z.to_le_bytes()).collect();
    json!({
        "timestamp": time(t_ns),
        "frame_id": frame,
        "pose": pose_m(&corner),
        "column_count": g.nx,
        "cell_size": {"x": mm(g.spacing_mm), "y": mm(g.spacing_mm)},
        "row_stride": 4 * g.nx,
        "cell_stride": 4,
        "fields": [{"name": "z_mm", "offset": 0, "type": NUMERIC_FLOAT32}],
        "data": base64::engine::general_purpose::STANDARD.encode(data),
    })
}

/// `foxglove.SceneUpdate` of one shot in `frame` (the tissue frame): entity `shot/INDEX`
/// with the beam as an arrow ending at the aim point and the nominal crater as a disk of
/// `crater_radius_mm` there; it stays for the whole session.
pub fn shot_scene_update(
    t_ns: u64,
    frame: &str,
    index: usize,
    shot: &Shot,
    energy_j: f64,
    crater_radius_mm: f64,
) -> Value {
    let v = DVec3::from_array(shot.beam_direction()).normalize();
    let aim = DVec3::from_array(shot.aim_mm());
    let arrow = DAffine3::from_rotation_translation(DQuat::from_rotation_arc(DVec3::X, v), aim - BEAM_ARROW_MM * v);
    let disk = DAffine3::from_translation(aim);
    let d = 2.0 * crater_radius_mm;
    json!({
        "deletions": [],
        "entities": [{
            "timestamp": time(t_ns),
            "frame_id": frame,
            "id": format!("shot/{index}"),
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": false,
            "metadata": [
                {"key": "index", "value": index.to_string()},
                {"key": "duty_pct", "value": format!("{:.3}", shot.duty_pct)},
                {"key": "energy_j", "value": format!("{energy_j:.4}")},
                {"key": "tilt_x_rad", "value": format!("{:.5}", shot.tilt_x_rad)},
                {"key": "tilt_y_rad", "value": format!("{:.5}", shot.tilt_y_rad)},
            ],
            "arrows": [{
                "pose": pose_m(&arrow),
                "shaft_length": mm(0.75 * BEAM_ARROW_MM),
                "shaft_diameter": mm(0.08),
                "head_length": mm(0.25 * BEAM_ARROW_MM),
                "head_diameter": mm(0.25),
                "color": rgba(1.0, 0.15, 0.15, 1.0),
            }],
            "cubes": [],
            "spheres": [],
            "cylinders": [{
                "pose": pose_m(&disk),
                "size": vec3_m(DVec3::new(d, d, CRATER_DISK_MM)),
                "bottom_scale": 1.0,
                "top_scale": 1.0,
                "color": rgba(1.0, 0.8, 0.0, 0.6),
            }],
            "lines": [],
            "triangles": [],
            "texts": [],
            "models": [],
        }],
    })
}

/// `foxglove.Log` of one `/event` record: its `kind` picks the level (`error` → ERROR,
/// `stop` → WARNING, anything else INFO), the message is the kind and the record.
pub fn log_of_event(t_ns: u64, event: &Value) -> Value {
    let kind = event["kind"].as_str().unwrap_or("event");
    let level = match kind {
        "error" => LogLevel::Error,
        "stop" => LogLevel::Warning,
        _ => LogLevel::Info,
    };
    let message = match event["message"].as_str() {
        Some(m) => format!("{kind}: {m}"),
        None => format!("{kind}: {event}"),
    };
    json!({
        "timestamp": time(t_ns),
        "level": level as u8,
        "message": message,
        "name": "rats.session",
        "file": "",
        "line": 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rats_engine::model::heightfield::Grid;

    #[test]
    fn every_channel_has_a_schema_whose_title_is_its_name_and_every_field_required() {
        for (_, name) in CHANNELS {
            let s = schema(name).unwrap_or_else(|| panic!("{name}"));
            assert_eq!(s["title"], name);
            let props: Vec<&String> = s["properties"].as_object().unwrap().keys().collect();
            let req: Vec<&str> = s["required"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap())
                .collect();
            assert_eq!(props.len(), req.len(), "{name}");
        }
        assert!(schema("foxglove.Nope").is_none());
    }

    #[test]
    fn a_transform_is_in_metres_with_a_unit_quaternion_and_split_time() {
        let a = DAffine3::from_rotation_translation(DQuat::from_rotation_z(0.5), DVec3::new(100.0, -20.0, 3.0));
        let m = frame_transform(1_700_000_000_123_456_789, "base", "flange", &a);
        assert_eq!(m["timestamp"], json!({"sec": 1_700_000_000u64, "nsec": 123_456_789}));
        assert!((m["translation"]["x"].as_f64().unwrap() - 0.1).abs() < 1e-12);
        assert!((m["translation"]["y"].as_f64().unwrap() + 0.02).abs() < 1e-12);
        let w = m["rotation"]["w"].as_f64().unwrap();
        let z = m["rotation"]["z"].as_f64().unwrap();
        assert!((w - 0.25f64.cos()).abs() < 1e-12 && (z - 0.25f64.sin()).abs() < 1e-12);
    }

    #[test]
    fn a_grid_holds_every_cell_as_little_endian_f32_rows_along_y() {
        let g = Grid {
            nx: 3,
            ny: 2,
            spacing_mm: 0.5,
            origin_mm: [1.0, 2.0],
        };
        let hf = Heightfield {
            grid: g,
            z_mm: vec![0.0, -1.0, -2.0, -3.0, -4.0, -5.5],
        };
        let m = grid(5, "tissue", &hf);
        assert_eq!(
            (m["column_count"].as_u64(), m["row_stride"].as_u64()),
            (Some(3), Some(12))
        );
        let data = base64::engine::general_purpose::STANDARD
            .decode(m["data"].as_str().unwrap())
            .unwrap();
        assert_eq!(data.len(), 6 * 4);
        let cell = |i: usize| f32::from_le_bytes(data[4 * i..4 * i + 4].try_into().unwrap());
        assert_eq!((cell(1), cell(5)), (-1.0, -5.5));
        assert!(
            (m["pose"]["position"]["x"].as_f64().unwrap() - 0.00075).abs() < 1e-12,
            "corner of cell 0"
        );
        assert!((m["cell_size"]["x"].as_f64().unwrap() - 0.0005).abs() < 1e-12);
    }

    #[test]
    fn a_shot_arrow_points_along_the_beam_and_ends_at_the_aim_point() {
        let shot = Shot {
            x_mm: 1.0,
            y_mm: -0.5,
            z_mm: -0.2,
            tilt_x_rad: 0.1,
            tilt_y_rad: -0.05,
            duty_pct: 60.0,
        };
        let m = shot_scene_update(1, "tissue", 7, &shot, 6.0, 0.4);
        let e = &m["entities"][0];
        assert_eq!(e["id"], "shot/7");
        let a = &e["arrows"][0];
        let p = &a["pose"];
        let q = DQuat::from_xyzw(
            p["orientation"]["x"].as_f64().unwrap(),
            p["orientation"]["y"].as_f64().unwrap(),
            p["orientation"]["z"].as_f64().unwrap(),
            p["orientation"]["w"].as_f64().unwrap(),
        );
        let start = DVec3::new(
            p["position"]["x"].as_f64().unwrap(),
            p["position"]["y"].as_f64().unwrap(),
            p["position"]["z"].as_f64().unwrap(),
        );
        let len = a["shaft_length"].as_f64().unwrap() + a["head_length"].as_f64().unwrap();
        let tip = start + q * DVec3::X * len;
        assert!(
            (tip - DVec3::from_array(shot.aim_mm()) / 1000.0).length() < 1e-12,
            "{tip}"
        );
        assert!((q * DVec3::X - DVec3::from_array(shot.beam_direction())).length() < 1e-12);
        assert!((e["cylinders"][0]["size"]["x"].as_f64().unwrap() - 0.0008).abs() < 1e-12);
    }

    #[test]
    fn event_levels_follow_their_kind() {
        let l = log_of_event(2, &json!({"kind": "error", "message": "laser refused"}));
        assert_eq!(
            (l["level"].as_u64(), l["message"].as_str()),
            (Some(4), Some("error: laser refused"))
        );
        assert_eq!(log_of_event(2, &json!({"kind": "stop", "why": "x"}))["level"], 3);
        assert_eq!(log_of_event(2, &json!({"kind": "plan", "shots": 3}))["level"], 2);
    }
}
