//! The daemon's own tests: limits, ownership, authentication, connection slots, faults.

use super::*;
use crate::devices::{Laser, PiLaser};
use std::io::{Read, Write};
use std::net::TcpStream;

fn daemon(cfg: Config) -> (Daemon, MemoryOutput, Arc<Mutex<Vec<Event>>>) {
    let out = MemoryOutput::default();
    out.state.lock().unwrap().0 = 55.0; // left on by a previous run
    let ev = Arc::new(Mutex::new(Vec::new()));
    let e2 = ev.clone();
    let d = Daemon::start(
        TcpListener::bind("127.0.0.1:0").unwrap(),
        cfg,
        Box::new(out.clone()),
        Hooks::events(Arc::new(move |e: &Event| e2.lock().unwrap().push(e.clone()))),
    )
    .unwrap();
    (d, out, ev)
}

fn duty(o: &MemoryOutput) -> f64 {
    o.state.lock().unwrap().0
}

fn raw(addr: SocketAddr) -> TcpStream {
    let s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    s
}

fn ask(s: &mut TcpStream, req: &str) -> serde_json::Value {
    s.write_all(req.as_bytes()).unwrap();
    let mut b = vec![0u8; 1024];
    let n = s.read(&mut b).unwrap();
    serde_json::from_slice(&b[..n]).unwrap()
}

/// Waits (up to 2 s) for an event matching `f`: events reach their sink on a thread of
/// their own.
fn wait_event(ev: &Arc<Mutex<Vec<Event>>>, f: impl Fn(&Event) -> bool) -> Event {
    let t0 = Instant::now();
    loop {
        if let Some(e) = ev.lock().unwrap().iter().find(|e| f(e)) {
            return e.clone();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(2),
            "no such event in {:?}",
            ev.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn wait_off(o: &MemoryOutput, limit: Duration) -> Option<Duration> {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if duty(o) == 0.0 {
            return Some(t0.elapsed());
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    None
}

#[test]
fn off_at_start_and_the_status_names_the_daemon_and_its_limits() {
    let (d, out, _) = daemon(Config::default());
    assert_eq!(duty(&out), 0.0, "the output is switched off before serving");
    let mut c = PiLaser::new("127.0.0.1", d.addr().port(), Duration::from_secs(1)).unwrap();
    let r = c.request(&Request::Status).unwrap();
    let info = r.daemon_info().unwrap();
    assert_eq!((info.deadman_s, info.max_on_s), (0.25, 2.0));
    assert!(c.daemon().is_some(), "the client detected the daemon from the reply");
}

#[test]
fn the_deadman_ends_an_emission_whose_owner_goes_silent() {
    let (d, out, ev) = daemon(Config::default());
    let mut s = raw(d.addr());
    assert_eq!(ask(&mut s, r#"{"action":"start","duty_cycle":0}"#)["status"], "ok");
    assert_eq!(
        ask(
            &mut s,
            r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":1.5}"#
        )["status"],
        "ok"
    );
    let t_on = Instant::now();
    assert_eq!(duty(&out), 40.0);
    // Keepalives hold it on past the deadman interval.
    let mut sent_at = Instant::now();
    for _ in 0..5 {
        std::thread::sleep(Duration::from_millis(100));
        sent_at = Instant::now();
        assert_eq!(ask(&mut s, r#"{"action":"keepalive"}"#)["duty_cycle"], 40.0);
    }
    let silent_at = Instant::now();
    let off = wait_off(&out, Duration::from_secs(1)).expect("the deadman switched it off");
    // The daemon counts from when it read the last keepalive: after it was sent and
    // before its reply came back (under load the two are milliseconds apart).
    let (after_sent, after_reply) = (sent_at.elapsed(), silent_at.elapsed());
    assert!(
        after_sent >= Duration::from_millis(250) && after_reply < Duration::from_millis(300),
        "off {after_sent:?} after the last keepalive was sent, {after_reply:?} after its reply \
         ({off:?} waited; on since {:?})",
        t_on.elapsed()
    );
    let st = ask(&mut s, r#"{"action":"status"}"#);
    assert!(st["off_reason"].as_str().unwrap().contains("deadman"), "{st}");
    wait_event(&ev, |e| e.kind == "off" && e.detail.contains("deadman"));
}

#[test]
fn closing_the_owner_connection_switches_the_output_off_at_once() {
    let (d, out, _) = daemon(Config::default());
    let mut s = raw(d.addr());
    ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    ask(&mut s, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    assert_eq!(duty(&out), 40.0);
    drop(s);
    let t = wait_off(&out, Duration::from_millis(200)).expect("off when the owner closed");
    assert!(t < Duration::from_millis(50), "{t:?}");
}

#[test]
fn the_on_time_limit_holds_however_often_set_pwm_is_resent() {
    let (d, out, _) = daemon(Config::default());
    let mut s = raw(d.addr());
    ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    let t0 = Instant::now();
    ask(
        &mut s,
        r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":0.3}"#,
    );
    while duty(&out) > 0.0 {
        assert!(t0.elapsed() < Duration::from_secs(1));
        // Re-sending does not extend it (and counts as a keepalive).
        ask(
            &mut s,
            r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":0.3}"#,
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let on = t0.elapsed();
    assert!(
        on >= Duration::from_millis(300) && on < Duration::from_millis(360),
        "{on:?}"
    );
    // Without max_on_s the daemon's own cap applies; above it, refused.
    let r = ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    assert_eq!(r["status"], "ok", "{r}");
    let r = ask(
        &mut s,
        r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":5}"#,
    );
    assert!(r["message"].as_str().unwrap().contains("longest emission"), "{r}");
    assert_eq!(duty(&out), 0.0);
}

#[test]
fn duty_ceiling_frequency_and_order_are_enforced() {
    let (d, out, _) = daemon(Config {
        duty_max_pct: 60.0,
        ..Config::default()
    });
    let mut s = raw(d.addr());
    let r = ask(&mut s, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    assert!(r["message"].as_str().unwrap().contains("before start"), "{r}");
    ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    for (req, want) in [
        (
            r#"{"action":"set_pwm","duty_cycle":61,"frequency":100}"#,
            "duty ceiling",
        ),
        (r#"{"action":"set_pwm","duty_cycle":40,"frequency":300}"#, "290"),
        (
            r#"{"action":"set_pwm","duty_cycle":null,"frequency":100}"#,
            "bad request",
        ),
    ] {
        let r = ask(&mut s, req);
        assert!(r["message"].as_str().unwrap().contains(want), "{req}: {r}");
        assert_eq!(duty(&out), 0.0);
        if want == "bad request" {
            break; // the connection is closed after a request it cannot parse
        }
    }
    let mut s = raw(d.addr());
    let r = ask(&mut s, r#"{"action":"start","duty_cycle":30}"#);
    assert!(r["message"].as_str().unwrap().contains("duty 0"), "{r}");
    assert_eq!(duty(&out), 0.0);
}

#[test]
fn stop_from_another_connection_and_shutdown_switch_it_off() {
    let (mut d, out, _) = daemon(Config {
        min_off_s: 0.0,
        ..Config::default()
    });
    let mut a = raw(d.addr());
    ask(&mut a, r#"{"action":"start","duty_cycle":0}"#);
    ask(&mut a, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    let mut b = raw(d.addr());
    // Another connection cannot take the emission over, but it can stop it.
    let r = ask(&mut b, r#"{"action":"set_pwm","duty_cycle":90,"frequency":100}"#);
    assert_eq!(r["status"], "error", "{r}");
    assert_eq!(ask(&mut b, r#"{"action":"stop"}"#)["status"], "ok");
    assert_eq!(duty(&out), 0.0);
    ask(&mut a, r#"{"action":"start","duty_cycle":0}"#);
    ask(&mut a, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    d.shutdown("test");
    assert_eq!(duty(&out), 0.0);
}

#[test]
fn one_shot_clients_are_bounded_by_the_on_time_limit_alone() {
    let (d, out, _) = daemon(Config {
        allow_one_shot_clients: true,
        max_on_s: 0.2,
        ..Config::default()
    });
    // The reference client: one connection per request.
    for req in [
        r#"{"action":"start","duty_cycle":0}"#,
        r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#,
    ] {
        let mut s = raw(d.addr());
        assert_eq!(ask(&mut s, req)["status"], "ok");
    }
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(duty(&out), 40.0, "the emission outlived its connection");
    let t = wait_off(&out, Duration::from_millis(400)).expect("the on-time limit ended it");
    assert!(t < Duration::from_millis(150), "{t:?}");
}

/// An output whose switch-off fails (or panics) while told to.
#[derive(Clone, Default)]
struct Faulty {
    mem: MemoryOutput,
    fail_off: Arc<AtomicBool>,
    panic_off: Arc<AtomicBool>,
}

impl PwmOutput for Faulty {
    fn set(&mut self, d: f64, f: f64) -> std::io::Result<()> {
        self.mem.set(d, f)
    }
    fn off(&mut self) -> std::io::Result<()> {
        if self.panic_off.swap(false, Ordering::SeqCst) {
            panic!("the output driver panicked");
        }
        if self.fail_off.load(Ordering::SeqCst) {
            return Err(std::io::Error::other("sysfs write failed"));
        }
        self.mem.off()
    }
    fn describe(&self) -> String {
        "a faulty output".into()
    }
}

fn faulty_daemon(cfg: Config, hooks: Hooks) -> (Daemon, Faulty) {
    let out = Faulty::default();
    let d = Daemon::start(
        TcpListener::bind("127.0.0.1:0").unwrap(),
        cfg,
        Box::new(out.clone()),
        hooks,
    )
    .unwrap();
    (d, out)
}

fn no_events() -> Hooks {
    Hooks::events(Arc::new(|_: &Event| {}))
}

/// Before the fix `stop` answered ok and `status` said off whatever `off()` returned.
#[test]
fn an_output_that_fails_to_switch_off_is_not_reported_as_off() {
    let (d, out) = faulty_daemon(Config::default(), no_events());
    let mut s = raw(d.addr());
    ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    ask(&mut s, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    out.fail_off.store(true, Ordering::SeqCst);
    let r = ask(&mut raw(d.addr()), r#"{"action":"stop"}"#);
    assert_eq!(r["status"], "error", "{r}");
    assert!(r["message"].as_str().unwrap().contains("may still be on"), "{r}");
    let st = ask(&mut s, r#"{"action":"status"}"#);
    assert_eq!(
        (st["running"].as_bool(), st["duty_cycle"].as_f64()),
        (Some(true), Some(40.0)),
        "{st}"
    );
    assert!(
        st["off_reason"].as_str().unwrap().contains("sysfs write failed"),
        "{st}"
    );
    let r = ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    assert!(r["message"].as_str().unwrap().contains("not switched off"), "{r}");
    // The supervisor retries every tick: once the output obeys, it reads off.
    out.fail_off.store(false, Ordering::SeqCst);
    wait_off(&out.mem, Duration::from_secs(1)).expect("the retry switched it off");
    let st = ask(&mut s, r#"{"action":"status"}"#);
    assert_eq!(
        (st["running"].as_bool(), st["duty_cycle"].as_f64()),
        (Some(false), Some(0.0)),
        "{st}"
    );
}

/// Before the fix every event was written under the state lock: a sink that blocks (a
/// stdout nobody drains) held every `stop` and the supervisor.
#[test]
fn a_blocked_event_sink_holds_neither_a_stop_nor_the_on_time_limit() {
    let gate = Arc::new(Mutex::new(()));
    let held = gate.lock().unwrap();
    let g2 = gate.clone();
    let out = MemoryOutput::default();
    let d = Daemon::start(
        TcpListener::bind("127.0.0.1:0").unwrap(),
        Config::default(),
        Box::new(out.clone()),
        Hooks::events(Arc::new(move |_: &Event| drop(g2.lock()))),
    )
    .unwrap();
    let mut a = raw(d.addr());
    ask(&mut a, r#"{"action":"start","duty_cycle":0}"#);
    ask(&mut a, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    assert_eq!(duty(&out), 40.0);
    let r = ask(&mut raw(d.addr()), r#"{"action":"stop"}"#);
    assert_eq!((r["status"].as_str(), duty(&out)), (Some("ok"), 0.0), "{r}");
    // The supervisor too: the on-time limit ends an emission while the sink is blocked.
    std::thread::sleep(Duration::from_millis(120)); // the minimum off time
    ask(&mut a, r#"{"action":"start","duty_cycle":0}"#);
    ask(
        &mut a,
        r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":0.05}"#,
    );
    wait_off(&out, Duration::from_secs(1)).expect("the on-time limit ended it");
    drop(held);
}

fn authed(d: &Daemon) -> (TcpStream, String) {
    let mut s = raw(d.addr());
    let st = ask(&mut s, r#"{"action":"status"}"#);
    assert_eq!(st["auth"], "hmac-sha256", "{st}");
    (s, st["nonce"].as_str().unwrap().to_string())
}

fn send_authed(s: &mut TcpStream, key: &auth::Key, nonce: &mut String, r: &Request) -> (Vec<u8>, serde_json::Value) {
    let bytes = r.encode_authenticated(key, nonce).unwrap();
    let reply = ask(s, std::str::from_utf8(&bytes).unwrap());
    *nonce = reply["nonce"].as_str().unwrap().to_string();
    (bytes, reply)
}

/// Before the fix any host could `start` + `set_pwm`, and any `start` cleared the
/// daemon's cut-off report.
#[test]
fn only_the_key_holder_fires_and_a_replayed_request_is_refused() {
    let key = auth::Key::generate();
    let (d, out, ev) = daemon(Config {
        key: Some(key.clone()),
        max_on_s: 0.1,
        ..Config::default()
    });
    // No proof, or a wrong one, from loopback: refused and logged.
    let mut s = raw(d.addr());
    let r = ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    assert!(r["message"].as_str().unwrap().contains("not authenticated"), "{r}");
    let wrong = Request::Start { duty_cycle: 0.0 }
        .encode_authenticated(&auth::Key::generate(), r["nonce"].as_str().unwrap())
        .unwrap();
    let r = ask(&mut s, std::str::from_utf8(&wrong).unwrap());
    assert!(r["message"].as_str().unwrap().contains("not authenticated"), "{r}");
    wait_event(&ev, |e| e.kind == "refused" && e.detail.contains("not authenticated"));
    // With the key: armed and on.
    let (mut a, mut nonce) = authed(&d);
    let (start_bytes, r) = send_authed(&mut a, &key, &mut nonce, &Request::Start { duty_cycle: 0.0 });
    assert_eq!(r["status"], "ok", "{r}");
    let (pwm_bytes, r) = send_authed(&mut a, &key, &mut nonce, &Request::pwm(40.0, 100.0));
    assert_eq!((r["status"].as_str(), duty(&out)), (Some("ok"), 40.0), "{r}");
    // The same bytes again, on the same connection or another: refused.
    let r = ask(&mut a, std::str::from_utf8(&pwm_bytes).unwrap());
    assert!(
        r["message"].as_str().unwrap().contains("not authenticated"),
        "replayed: {r}"
    );
    let mut other = raw(d.addr());
    let r = ask(&mut other, std::str::from_utf8(&start_bytes).unwrap());
    assert!(
        r["message"].as_str().unwrap().contains("not authenticated"),
        "replayed elsewhere: {r}"
    );
    // The on-time limit cuts it; the reason stays for the owner until it acknowledges.
    wait_off(&out, Duration::from_secs(1)).unwrap();
    let (mut b, mut nb) = authed(&d);
    send_authed(&mut b, &key, &mut nb, &Request::Start { duty_cycle: 0.0 });
    let st = ask(&mut a, r#"{"action":"status"}"#);
    assert!(
        st["off_reason"].as_str().unwrap().contains("on-time"),
        "another start hid it: {st}"
    );
    let r = ask(&mut other, r#"{"action":"ack"}"#);
    assert!(r["message"].as_str().unwrap().contains("not authenticated"), "{r}");
    let r = ask(&mut a, r#"{"action":"ack"}"#);
    assert_eq!(
        (r["status"].as_str(), r.get("off_reason")),
        (Some("ok"), None),
        "the owner acks: {r}"
    );
}

#[test]
fn the_arming_connection_owns_the_output_and_emissions_keep_an_off_time() {
    let (d, out, _) = daemon(Config {
        min_off_s: 0.2,
        ..Config::default()
    });
    let mut a = raw(d.addr());
    let mut b = raw(d.addr());
    ask(&mut a, r#"{"action":"start","duty_cycle":0}"#);
    let r = ask(&mut b, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    assert!(r["message"].as_str().unwrap().contains("armed by connection"), "{r}");
    let r = ask(&mut b, r#"{"action":"start","duty_cycle":0}"#);
    assert!(r["message"].as_str().unwrap().contains("armed by connection"), "{r}");
    ask(&mut a, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    ask(&mut a, r#"{"action":"stop"}"#);
    ask(&mut a, r#"{"action":"start","duty_cycle":0}"#);
    let r = ask(&mut a, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    assert!(r["message"].as_str().unwrap().contains("minimum off time"), "{r}");
    assert_eq!(duty(&out), 0.0);
    std::thread::sleep(Duration::from_millis(220));
    let r = ask(&mut a, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    assert_eq!((r["status"].as_str(), duty(&out)), (Some("ok"), 40.0), "{r}");
}

#[test]
fn a_peer_outside_the_allowlist_is_closed_at_once() {
    let (d, _, ev) = daemon(Config {
        allow: vec!["10.9.8.7".parse().unwrap()],
        ..Config::default()
    });
    let mut s = raw(d.addr());
    let _ = s.write_all(br#"{"action":"status"}"#);
    let mut b = [0u8; 64];
    assert!(matches!(s.read(&mut b), Ok(0) | Err(_)), "served a peer it should not");
    wait_event(&ev, |e| e.kind == "refused" && e.detail.contains("not an allowed peer"));
}

/// Before the fix 16 idle clients took every slot (a fresh `stop` was closed at once)
/// and whitespace kept a connection alive for ever.
#[test]
fn idle_clients_never_starve_stop_and_whitespace_is_idle() {
    let (d, out, _) = daemon(Config {
        idle_timeout: Duration::from_millis(300),
        ..Config::default()
    });
    let mut owner = raw(d.addr());
    ask(&mut owner, r#"{"action":"start","duty_cycle":0}"#);
    ask(&mut owner, r#"{"action":"set_pwm","duty_cycle":40,"frequency":100}"#);
    let idle: Vec<TcpStream> = (0..16).map(|_| raw(d.addr())).collect();
    // Those beyond the limits held a reserved slot for RESTRICTED_IDLE at most.
    std::thread::sleep(RESTRICTED_IDLE * 3);
    let r = ask(&mut raw(d.addr()), r#"{"action":"stop"}"#);
    assert_eq!((r["status"].as_str(), duty(&out)), (Some("ok"), 0.0), "{r}");
    // A restricted connection serves stop and status only.
    let r = ask(&mut raw(d.addr()), r#"{"action":"start","duty_cycle":0}"#);
    assert!(
        r["message"].as_str().unwrap().contains("only send stop or status"),
        "{r}"
    );
    drop(idle);
    // Whitespace every 20 ms is no request: closed at the idle timeout.
    let mut ws = raw(d.addr());
    ask(&mut ws, r#"{"action":"status"}"#);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1500) {
        if ws.write_all(b" \n").is_err() {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut b = [0u8; 8];
    ws.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    let r = ws.read(&mut b);
    assert!(
        matches!(&r, Ok(0))
            || r.as_ref()
                .is_err_and(|e| e.kind() == std::io::ErrorKind::ConnectionReset),
        "whitespace kept it open for {:?}: {r:?}",
        t0.elapsed()
    );
}

/// Before the fix a panic ended the supervisor silently: the deadman and the on-time
/// limit stopped, the daemon went on serving.
#[test]
fn a_supervisor_that_panics_switches_off_and_stops_serving() {
    let ticks = Arc::new(AtomicU64::new(0));
    let t2 = ticks.clone();
    let (d, out) = faulty_daemon(
        Config::default(),
        Hooks {
            tick: Some(Arc::new(move || {
                t2.fetch_add(1, Ordering::SeqCst);
            })),
            ..no_events()
        },
    );
    let mut s = raw(d.addr());
    ask(&mut s, r#"{"action":"start","duty_cycle":0}"#);
    ask(
        &mut s,
        r#"{"action":"set_pwm","duty_cycle":40,"frequency":100,"max_on_s":0.05}"#,
    );
    out.panic_off.store(true, Ordering::SeqCst);
    let t0 = Instant::now();
    while d.fatal().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(2), "no fatal error");
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(d.fatal().unwrap().contains("supervisor panicked"), "{:?}", d.fatal());
    assert_eq!(duty(&out.mem), 0.0, "switched off after the panic");
    let n = ticks.load(Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(ticks.load(Ordering::SeqCst), n, "the watchdog is no longer fed");
}
