//! How fast the rig's safety acts, measured on the simulated rig and the real daemon
//! binary (docs/lab-rig.md quotes it):
//!
//! ```text
//! cargo build --release -p rats-hardware --bins --examples
//! target/release/examples/safety_latency [--repeat 10]
//! ```
//!
//! 1. A rotation of the flange when the laser comes on: RTDE samples the controller sent
//!    from the laser's switch-on to its switch-off.
//! 2. RTDE stalled while emitting: time from the last sample to the laser's switch-off,
//!    against 3 RTDE periods plus one stop round trip on a fresh connection.
//! 3. `rats-laserd` with its stdout blocked (a pipe nobody reads, filled): time for a
//!    `stop` from another connection to be answered, the output off.
//! 4. 16 idle clients connected: the same for a fresh connection's `stop`.

use rats_engine::model::shot::Shot;
use rats_engine::scenario::Scenario;
use rats_hardware::executor::Options;
use rats_hardware::plan::Plan;
use rats_hardware::sessions::{connect_sim, execute_plan, start_sim, PlanJob, Session, SimRigSpec};
use rats_hardware::sim::Faults;
use std::collections::BTreeSet;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn scenario() -> Scenario {
    Scenario::from_toml(
        "name = \"tiny\"\n[grid]\nsize_mm = [4.0, 4.0]\n[objective]\nkind = \"rect_well\"\nsize_mm = [2.0, 2.0]\ndepth_mm = 1.0\n[run]\nmax_shots = 4\n",
        "tiny.toml",
        ".".into(),
    )
    .expect("the example's scenario")
}

/// One shot through the simulated rig with `faults` at time scale `scale`; the world's
/// trace, the session's error and the RTDE rate.
fn one_shot(faults: Faults, scale: f64) -> (rats_hardware::sim::Trace, String, f64) {
    let sc = scenario();
    let scene = sc.build_scene(1).expect("scene");
    let dir = tempfile::tempdir().expect("temp dir");
    let (mut sim, rig) = start_sim(SimRigSpec::new(&sc, &scene, 1, scale, &dir.path().join("oct"))).expect("sim rig");
    sim.state().faults = faults;
    let shot = Shot {
        x_mm: 0.0,
        y_mm: 0.0,
        z_mm: 0.0,
        tilt_x_rad: 0.0,
        tilt_y_rad: 0.0,
        duty_pct: 40.0,
    };
    let plan = Plan::new(Some("tiny".into()), Some(1), None, vec![shot]);
    let fired = BTreeSet::new();
    let dev = connect_sim(&mut sim, &rig).expect("devices");
    let log = dir.path().join("s.mcap");
    let r = execute_plan(
        PlanJob {
            plan: &plan,
            source: "plan.json",
            already_fired: &fired,
            resumed_from: None,
            final_scan_grid: None,
        },
        dev,
        Session {
            rig: &rig,
            log_path: &log,
            opts: Options {
                time_scale: scale,
                ..Options::default()
            },
        },
    );
    let err = r.err().map(|e| e.to_string()).unwrap_or_default();
    let t = sim.state().trace.clone();
    (t, err, rig.robot.rtde_frequency_hz)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn ask(s: &mut TcpStream, req: &str) -> serde_json::Value {
    s.write_all(req.as_bytes()).expect("write");
    let mut b = vec![0u8; 1024];
    let n = s.read(&mut b).expect("read");
    serde_json::from_slice(&b[..n]).expect("a JSON reply")
}

fn connect(port: u16) -> TcpStream {
    let s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(2))).ok();
    s
}

/// A `rats-laserd --output sim` child (no key, no off time) and its port; stdout piped.
fn daemon() -> (std::process::Child, u16, std::process::ChildStdout) {
    let bin = std::env::current_exe()
        .expect("exe")
        .parent()
        .and_then(|p| p.parent())
        .map(|p| p.join("rats-laserd"))
        .expect("target dir");
    let mut c = Command::new(&bin)
        .args(["--output", "sim", "--listen", "127.0.0.1:0", "--min-off-s", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e} (cargo build --release -p rats-hardware --bins)", bin.display()));
    let mut out = c.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(&mut out).read_line(&mut line).expect("the start event");
    let port = line
        .split("serving 127.0.0.1:")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|p| p.parse().ok())
        .expect("the port in the start event");
    (c, port, out)
}

/// Time for a fresh connection's `stop` to be answered while `owner` emits; the status
/// after it must say off.
fn stop_latency(port: u16, owner: &mut TcpStream) -> f64 {
    ask(owner, r#"{"action":"start","duty_cycle":0}"#);
    ask(
        owner,
        r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":2}"#,
    );
    let t0 = Instant::now();
    let mut s = connect(port);
    let r = ask(&mut s, r#"{"action":"stop"}"#);
    let dt = t0.elapsed().as_secs_f64() * 1e3;
    assert_eq!(r["status"], "ok", "{r}");
    let st = ask(owner, r#"{"action":"status"}"#);
    assert_eq!(st["duty_cycle"].as_f64(), Some(0.0), "{st}");
    dt
}

fn main() {
    let repeat: usize = std::env::args()
        .skip_while(|a| a != "--repeat")
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap_or(10);

    let mut samples = Vec::new();
    for _ in 0..repeat {
        let (t, err, _) = one_shot(
            Faults {
                rotate_when_on_deg: 0.3,
                ..Faults::default()
            },
            0.01,
        );
        assert!(err.contains("moved while the laser was armed"), "{err}");
        samples.push((t.off_at_sample.unwrap_or(0) - t.on_at_sample.unwrap_or(0)) as f64);
    }
    let max = samples.iter().cloned().fold(0.0, f64::max);
    println!(
        "rotation during the exposure: laser off after {} RTDE samples (median of {repeat}), {max} at most",
        median(&mut samples)
    );

    let mut gaps = Vec::new();
    let mut period_ms = 0.0;
    for _ in 0..repeat {
        let (t, err, hz) = one_shot(
            Faults {
                rtde_stall_when_on: true,
                ..Faults::default()
            },
            0.05,
        ); // a 75 ms exposure: longer than the 24 ms window
        assert!(err.contains("RTDE sample newer"), "{err}");
        period_ms = 1e3 / hz;
        let (a, b) = (t.last_sample_at_off.expect("a sample"), t.off_at.expect("off"));
        gaps.push(b.saturating_duration_since(a).as_secs_f64() * 1e3);
    }
    let max = gaps.iter().cloned().fold(0.0, f64::max);
    // One stop round trip on a fresh connection, for the comparison.
    println!("(the simulated rig's RTDE at {:.0} Hz)", 1e3 / period_ms);
    let (mut c, port, out) = daemon();
    let mut owner = connect(port);
    let mut rt: Vec<f64> = (0..repeat).map(|_| stop_latency(port, &mut owner)).collect();
    let rt_med = median(&mut rt);
    println!(
        "RTDE stalled while emitting: laser off {:.1} ms after the last sample (median of {repeat}; {max:.1} ms at most); 3 periods = {:.1} ms, one stop round trip {rt_med:.2} ms",
        median(&mut gaps),
        3.0 * period_ms
    );

    // Stdout blocked: nobody reads `out`; refused requests fill the pipe with events.
    let mut spam = connect(port);
    for _ in 0..3000 {
        ask(&mut spam, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    }
    std::thread::sleep(Duration::from_millis(100));
    let mut blocked: Vec<f64> = (0..repeat).map(|_| stop_latency(port, &mut owner)).collect();
    let max = blocked.iter().cloned().fold(0.0, f64::max);
    println!(
        "stdout blocked (a full pipe): a fresh stop answered, output off, in {:.2} ms (median of {repeat}; {max:.2} ms at most)",
        median(&mut blocked)
    );

    let idle: Vec<TcpStream> = (0..16).map(|_| connect(port)).collect();
    std::thread::sleep(Duration::from_millis(200));
    let mut idle_lat: Vec<f64> = (0..repeat).map(|_| stop_latency(port, &mut owner)).collect();
    let max = idle_lat.iter().cloned().fold(0.0, f64::max);
    println!(
        "16 idle clients connected: a fresh stop answered, output off, in {:.2} ms (median of {repeat}; {max:.2} ms at most)",
        median(&mut idle_lat)
    );
    drop(idle);
    drop(out);
    let _ = c.kill();
    let _ = c.wait();
}
