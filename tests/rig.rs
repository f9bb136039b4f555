//! `rats rig serve --sim` driven by real clients: `rats execute --rig lab` killed with
//! SIGKILL, SIGTERM and SIGHUP mid-exposure (the laser daemon must switch the laser
//! off), and SDU's `ur_rtde` Python package reading the simulated arm.

use crate::util::rats_bin;
use rats_hardware::rig_config::RigConfig;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A `rats rig serve --sim` child; SIGTERM and wait on drop.
struct Served {
    child: Child,
    rig: RigConfig,
    config: PathBuf,
    _dir: tempfile::TempDir,
}

impl Served {
    fn start(extra: &[&str]) -> Served {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("rig.toml");
        let mut child = Command::new(rats_bin())
            .args(["rig", "serve", "--sim", "--write-config", config.to_str().unwrap()])
            .arg("--oct-dir")
            .arg(dir.path().join("oct"))
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let t0 = Instant::now();
        let mut text = String::new();
        loop {
            let l = rx
                .recv_timeout(Duration::from_secs(60).saturating_sub(t0.elapsed()))
                .unwrap_or_else(|_| panic!("rats rig serve did not come up: {text}"));
            text += &l;
            text += "\n";
            if l.starts_with("serving until Ctrl-C") {
                break;
            }
        }
        for want in ["RTDE", "URScript", "dashboard", "laser", "OCT", "--- rig.toml ---"] {
            assert!(text.contains(want), "{want} missing from:\n{text}");
        }
        let rig = RigConfig::load(&config).unwrap();
        Served {
            child,
            rig,
            config,
            _dir: dir,
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let _ = self.child.wait();
    }
}

/// The laser daemon's `status`, asked on a connection of its own.
fn laser_status(port: u16) -> serde_json::Value {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    s.write_all(br#"{"action":"status"}"#).unwrap();
    let mut b = vec![0u8; 1024];
    let n = s.read(&mut b).unwrap();
    serde_json::from_slice(&b[..n]).unwrap()
}

fn duty(port: u16) -> f64 {
    laser_status(port)["duty_cycle"].as_f64().unwrap()
}

fn write_plan(dir: &Path, n: usize) -> PathBuf {
    let shots: Vec<serde_json::Value> = (0..n)
        .map(|i| {
            serde_json::json!({"x_mm": -0.5 + 0.5 * i as f64, "y_mm": 0.0, "z_mm": 0.0,
                               "tilt_x_rad": 0.0, "tilt_y_rad": 0.0, "duty_pct": 40.0})
        })
        .collect();
    let p = dir.join("plan.json");
    let plan = serde_json::json!({"format": "rats-plan", "version": 1, "frame": "tissue",
                                  "scenario": "small_well", "seed": 1, "shots": shots});
    std::fs::write(&p, plan.to_string()).unwrap();
    p
}

fn execute(srv: &Served, plan: &Path, log: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(rats_bin());
    c.args(["execute", plan.to_str().unwrap(), "--rig", "lab", "--open-loop"])
        .arg("--config")
        .arg(&srv.config)
        .arg("--log")
        .arg(log)
        .args(extra);
    c
}

/// Waits for the laser to come on (the first shot's exposure), then 300 ms more.
fn wait_mid_exposure(port: u16, child: &mut Child) {
    let t0 = Instant::now();
    while duty(port) == 0.0 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "rats execute ended before the laser came on"
        );
        assert!(t0.elapsed() < Duration::from_secs(60), "the laser never came on");
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(300));
    assert!(duty(port) > 0.0, "mid-exposure");
}

/// Polls the daemon until the laser is off; how long that took.
fn time_until_off(port: u16, since: Instant) -> Duration {
    while duty(port) > 0.0 {
        assert!(since.elapsed() < Duration::from_secs(5), "the laser stayed on");
    }
    since.elapsed()
}

/// The arm's TCP pose twice, 100 ms apart, through RTDE: unchanged.
fn assert_arm_still(rig: &RigConfig) {
    use rats_hardware::devices::{Arm, UrClient};
    let r = &rig.robot;
    let mut arm = UrClient::connect(&r.host, r.rtde_port, r.script_port, 125.0, Duration::from_secs(1)).unwrap();
    let a = arm.state().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let b = arm.state().unwrap();
    assert!(b.timestamp_s > a.timestamp_s);
    assert_eq!(a.tcp_pose, b.tcp_pose, "the arm moved");
}

/// `kill -9` of `rats execute` in the middle of an exposure: nothing in that process
/// runs again, but the kernel closes its sockets, and the daemon switches the laser off
/// when the owner's connection closes — within the deadman interval in any case (a PC
/// that loses power or its network sends no FIN: the deadman alone ends it then; see
/// the laserd unit tests). The log holds the `fire` record (synced before the laser
/// opened), so the resume skips exactly that shot.
#[test]
fn kill_9_of_rats_execute_mid_exposure_the_laser_daemon_switches_the_laser_off() {
    let srv = Served::start(&["--any-ports"]);
    let dir = tempfile::tempdir().unwrap();
    let plan = write_plan(dir.path(), 3);
    let log = dir.path().join("k.mcap");
    let port = srv.rig.laser.port;
    let deadman_s = laser_status(port)["deadman_s"].as_f64().unwrap();
    let mut child = execute(&srv, &plan, &log, &[])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_mid_exposure(port, &mut child);
    let t_kill = Instant::now();
    child.kill().unwrap(); // SIGKILL
    let off = time_until_off(port, t_kill);
    child.wait().unwrap();
    eprintln!(
        "MEASURED kill -9 mid-exposure: laser off {:.1} ms after SIGKILL (deadman interval {:.0} ms)",
        off.as_secs_f64() * 1e3,
        deadman_s * 1e3
    );
    assert!(off.as_secs_f64() < deadman_s, "off after {off:?}");
    let st = laser_status(port);
    assert!(st["off_reason"].as_str().unwrap().contains("owner connection"), "{st}");
    assert_arm_still(&srv.rig);
    // The log: cut off, but with the fire record of the shot that was on.
    let c = rats_hardware::log::read_log(&log).unwrap();
    assert!(!c.finished);
    assert_eq!(c.unconfirmed(), vec![0], "shot 0 fired, never confirmed");
    // Resume: exactly the two other shots.
    let log2 = dir.path().join("r.mcap");
    let o = Command::new(rats_bin())
        .args([
            "execute",
            "--resume",
            log.to_str().unwrap(),
            "--rig",
            "lab",
            "--open-loop",
        ])
        .arg("--config")
        .arg(&srv.config)
        .arg("--log")
        .arg(&log2)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(e.contains("2 shots fired, 1 skipped"), "{e}");
}

/// SIGTERM and SIGHUP (a closed terminal, a service manager) reach the same handler as
/// Ctrl-C (ctrlc's `termination` feature): the session stops the laser, then the arm,
/// and finishes its log. Before, both ended the process with no cleanup.
#[test]
fn sigterm_and_sighup_end_the_session_with_the_laser_off_and_the_log_closed() {
    let srv = Served::start(&["--any-ports"]);
    let port = srv.rig.laser.port;
    for sig in ["TERM", "HUP"] {
        let dir = tempfile::tempdir().unwrap();
        let plan = write_plan(dir.path(), 3);
        let log = dir.path().join("s.mcap");
        let mut child = execute(&srv, &plan, &log, &[])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        wait_mid_exposure(port, &mut child);
        let t_sig = Instant::now();
        let k = Command::new("kill")
            .args([&format!("-{sig}"), &child.id().to_string()])
            .status()
            .unwrap();
        assert!(k.success());
        let off = time_until_off(port, t_sig);
        let o = child.wait_with_output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        eprintln!(
            "MEASURED SIG{sig} mid-exposure: laser off {:.1} ms after the signal",
            off.as_secs_f64() * 1e3
        );
        assert!(off < Duration::from_millis(250), "SIG{sig}: off after {off:?}");
        assert_eq!(o.status.code(), Some(2), "SIG{sig}: {e}");
        assert!(e.contains("interrupted"), "SIG{sig}: {e}");
        let st = laser_status(port);
        assert!(
            st["off_reason"].is_null(),
            "the client's own stop, not the daemon's: {st}"
        );
        let c = rats_hardware::log::read_log(&log).unwrap();
        assert!(c.finished && c.damaged.is_none(), "SIG{sig}: log not finished");
        assert!(c.events.iter().any(|v| v["kind"] == "stop"), "SIG{sig}: no stop event");
        assert_arm_still(&srv.rig);
    }
}

/// The daemon of `rats rig serve --sim` has a key, and rig.toml holds it: a client in
/// Python's standard library (`scripts/laser_auth_check.py`, its own HMAC) is refused
/// without the proof, accepted with it, and refused when it replays a request. Before,
/// any client's `start` + `set_pwm` was answered ok.
#[test]
fn the_simulated_daemon_fires_only_for_the_holder_of_rig_toml_s_key() {
    let srv = Served::start(&[]);
    let key = srv
        .rig
        .laser
        .key
        .as_ref()
        .expect("rig.toml holds the daemon's key")
        .0
        .clone();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/laser_auth_check.py");
    let o = Command::new(python())
        .arg(&script)
        .args(["127.0.0.1", &srv.rig.laser.port.to_string(), &key])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["status"]["auth"], "hmac-sha256", "{v}");
    let msg = |k: &str| v[k]["message"].as_str().unwrap_or("").to_string();
    assert!(msg("plain_start").contains("not authenticated"), "{v}");
    assert_eq!(v["signed_start"]["status"], "ok", "{v}");
    assert_eq!(v["signed_set_pwm"]["status"], "ok", "{v}");
    assert!(msg("replayed_set_pwm").contains("not authenticated"), "{v}");
    assert_eq!(v["stop"]["status"], "ok", "{v}");
    let printed = std::fs::read_to_string(&srv.config).unwrap();
    assert!(printed.contains(&key), "the key is in the rig.toml written");
}

/// The interpreter the Python checks run with: `$PYTHON` (CI's venv), else `python3`.
fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn ur_rtde_installed() -> bool {
    Command::new(python())
        .args(["-c", "import rtde_receive"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// SDU's `ur_rtde` (`RTDEReceiveInterface`, its default 58-variable recipe, port 30004
/// hard-coded) reads the simulated arm: `actual_q` is the scan pose of the printed
/// rig.toml, `actual_TCP_pose` is FK of it. Needs `pip install ur_rtde`; without it the
/// test says it skipped. Serves on the lab's ports (ur_rtde cannot be told another).
#[test]
fn ur_rtde_reads_actual_q_and_tcp_pose_of_the_simulated_arm() {
    if !ur_rtde_installed() {
        assert!(
            std::env::var("RATS_REQUIRE_PY_DEPS").as_deref() != Ok("1"),
            "RATS_REQUIRE_PY_DEPS=1 but {} cannot import rtde_receive (pip install ur_rtde)",
            python()
        );
        eprintln!("SKIPPED ur_rtde_reads_actual_q_and_tcp_pose_of_the_simulated_arm: python3 cannot import rtde_receive (pip install ur_rtde)");
        return;
    }
    let srv = Served::start(&[]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/ur_rtde_read.py");
    let o = Command::new(python()).arg(&script).arg("127.0.0.1").output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let q: Vec<f64> = v["actual_q"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let want_q = srv.rig.robot.scan_joints_deg.map(f64::to_radians);
    for (a, b) in q.iter().zip(want_q) {
        assert!((a - b).abs() < 1e-9, "actual_q {q:?} vs scan pose {want_q:?}");
    }
    let pose: Vec<f64> = v["actual_TCP_pose"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let pose: [f64; 6] = pose.try_into().unwrap();
    let fk = rats_hardware::chain::m_to_mm(&rats_hardware::kinematics::forward(&want_q))
        * rats_hardware::chain::ur_pose_to_affine_mm(&srv.rig.robot.tcp_offset);
    let (dp_mm, da) = rats_hardware::kinematics::pose_distance(&fk, &rats_hardware::chain::ur_pose_to_affine_mm(&pose));
    assert!(
        dp_mm < 1e-6 && da < 1e-9,
        "actual_TCP_pose {pose:?}: {dp_mm} mm, {da} rad from FK"
    );
    assert_eq!(v["robot_mode"], 7, "RUNNING");
    assert_eq!(v["safety_mode"], 1, "NORMAL");
}
