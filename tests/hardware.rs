//! End-to-end tests of `rats plan --out`, `rats execute --rig sim`, `rats log summary`
//! and Ctrl-C (a real SIGINT to the `rats execute` child).

use crate::util::{rats, rats_bin};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TINY: &str = r#"
name = "tiny"
[grid]
size_mm = [4.0, 4.0]
[objective]
kind = "rect_well"
size_mm = [2.0, 2.0]
depth_mm = 1.0
[planner]
nodes = 400
horizon = 40
"#;

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn make_plan(dir: &Path) -> PathBuf {
    let sc = dir.join("tiny.toml");
    std::fs::write(&sc, TINY).unwrap();
    let plan = dir.join("plan.json");
    let o = rats(&[
        "plan",
        sc.to_str().unwrap(),
        "--seed",
        "3",
        "--backend",
        "cpu",
        "--out",
        plan.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    plan
}

#[test]
fn plan_out_then_execute_on_the_simulated_rig_then_summarise_the_log() {
    let dir = tempfile::tempdir().unwrap();
    let plan = make_plan(dir.path());
    let n = serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&plan).unwrap()).unwrap()["shots"]
        .as_array()
        .unwrap()
        .len();
    assert!(n > 0);
    let log = dir.path().join("s.mcap");
    let o = rats(&[
        "execute",
        plan.to_str().unwrap(),
        "--rig",
        "sim",
        "--log",
        log.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains("laser emitting = false"),
        "{}",
        text(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["true_metrics"]["removed_volume_mm3"].as_f64().unwrap() > 0.1, "{v}");
    let o = rats(&["log", "summary", log.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let s = text(&o.stdout);
    assert!(
        s.contains(&format!("{n} planned, {n} fired")) && s.contains("outcome: ok") && s.contains("finished"),
        "{s}"
    );
}

#[test]
fn a_plan_with_an_unknown_field_is_rejected_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let plan = make_plan(dir.path());
    let t = std::fs::read_to_string(&plan)
        .unwrap()
        .replacen("\"duty_pct\"", "\"power_w\": 3, \"duty_pct\"", 1);
    std::fs::write(&plan, t).unwrap();
    let log = dir.path().join("bad.mcap");
    let o = rats(&[
        "execute",
        plan.to_str().unwrap(),
        "--rig",
        "sim",
        "--log",
        log.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = text(&o.stderr);
    assert!(e.contains("plan.json") && e.contains("power_w"), "{e}");
    assert!(!log.exists(), "nothing started");
}

#[test]
fn sigint_mid_session_stops_the_laser_finishes_the_log_and_resume_fires_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("tiny.toml");
    std::fs::write(&sc, TINY).unwrap();
    let shots: Vec<serde_json::Value> = (0..12)
        .map(|i| {
            serde_json::json!({"x_mm": -0.75 + 0.5 * (i % 4) as f64, "y_mm": -0.5 + 0.5 * (i / 4) as f64, "z_mm": 0.0,
                                    "tilt_x_rad": 0.0, "tilt_y_rad": 0.0, "duty_pct": 35.0})
        })
        .collect();
    let plan = dir.path().join("plan.json");
    let p = serde_json::json!({"format": "rats-plan", "version": 1, "frame": "tissue", "scenario": sc.to_str().unwrap(), "seed": 1, "shots": shots});
    std::fs::write(&plan, p.to_string()).unwrap();
    let n = serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&plan).unwrap()).unwrap()["shots"]
        .as_array()
        .unwrap()
        .len();
    let log = dir.path().join("s.mcap");
    // Time scale 0.3: a shot takes ~0.6 s, so the signal lands mid-session.
    let child = Command::new(rats_bin())
        .args([
            "execute",
            plan.to_str().unwrap(),
            "--rig",
            "sim",
            "--time-scale",
            "0.3",
            "--open-loop",
            "--log",
            log.to_str().unwrap(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !log.exists() && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(1200));
    let k = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let o = child.wait_with_output().unwrap();
    let e = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("interrupted") && e.contains("Ctrl-C"), "{e}");
    assert!(
        e.contains("laser emitting = false")
            && e.contains("arm moving = false")
            && e.contains("interlock violations = 0"),
        "{e}"
    );
    let s = text(&rats(&["log", "summary", log.to_str().unwrap()]).stdout);
    assert!(s.contains("finished (summary") && s.contains("outcome: error"), "{s}");
    let fired: usize = s
        .split(" planned, ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(fired > 0 && fired < n, "fired {fired} of {n}");
    let log2 = dir.path().join("r.mcap");
    let o = rats(&[
        "execute",
        "--resume",
        log.to_str().unwrap(),
        "--rig",
        "sim",
        "--open-loop",
        "--log",
        log2.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains(&format!("{} shots fired, {fired} skipped", n - fired)),
        "{}",
        text(&o.stderr)
    );
}

/// `rats plan --out` plans against the plant's worst case and says so in the file; a
/// plan made against the nominal constraint (here hand-written, no `planned_against`)
/// is not executed open loop unless `--open-loop` says to. Before, any plan ran open
/// loop against the nominal constraint.
#[test]
fn a_nominal_plan_is_not_executed_open_loop_unless_asked() {
    let dir = tempfile::tempdir().unwrap();
    let plan = make_plan(dir.path());
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&plan).unwrap()).unwrap();
    assert_eq!(v["planned_against"], "plant_allowance", "{v}");
    let mut nominal = v.clone();
    nominal.as_object_mut().unwrap().remove("planned_against");
    let p2 = dir.path().join("nominal.json");
    std::fs::write(&p2, nominal.to_string()).unwrap();
    let log = dir.path().join("n.mcap");
    let args = [
        "execute",
        p2.to_str().unwrap(),
        "--rig",
        "sim",
        "--log",
        log.to_str().unwrap(),
    ];
    let o = rats(&args);
    assert_eq!(o.status.code(), Some(2));
    let e = text(&o.stderr);
    assert!(e.contains("nominal constraint") && e.contains("--open-loop"), "{e}");
    assert!(!log.exists(), "nothing started");
    let o = rats(&[&args[..], &["--open-loop"]].concat());
    assert!(o.status.success(), "{}", text(&o.stderr));
}

/// `rats run --rig sim` honours `--out` (the run's files land there, the session log
/// beside them) and `--json` (stdout is the metrics object and nothing else).
#[test]
fn run_through_the_rig_honours_out_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("tiny.toml");
    std::fs::write(&sc, format!("{TINY}[run]\nmax_shots = 4\nrescan_every = 2\n")).unwrap();
    let out = dir.path().join("out");
    let o = rats(&[
        "run",
        sc.to_str().unwrap(),
        "--rig",
        "sim",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&o.stdout)));
    assert_eq!(v["rig"], "sim", "{v}");
    assert!(out.join("metrics.json").is_file() && out.join("session.mcap").is_file());
}
