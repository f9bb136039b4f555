//! The laser daemon: what runs on the laser's Raspberry Pi and keeps the laser off
//! whatever happens to the PC that drives it. The binary is `rats-laserd`
//! (`hardware/src/bin/rats-laserd.rs`); the simulated rig runs this same code on a thread
//! with a simulated output, so the tests exercise what runs on the Pi.
//!
//! It speaks the SPEC §10 JSON-over-TCP protocol ([`crate::laser_proto`]: requests framed
//! the reference client's way — one JSON object, no newline, one or more per connection —
//! replies of at most 1024 bytes) and enforces, on its own:
//! - **off at start, off on exit**: the output is switched off before the port opens, when
//!   the daemon is shut down or dropped, and (in the binary) on SIGINT, SIGTERM, SIGHUP and
//!   SIGQUIT. SIGKILL cannot be caught: `rats-laserd --off` switches the output off and
//!   exits, for a service manager's stop hook (`ExecStopPost=`).
//! - **a maximum on-time**: an emission ends `max_on_s` after it started (the client sends
//!   its exposure with `set_pwm`; without it, and never more than, [`Config::max_on_s`]).
//!   A `set_pwm` while emitting does not restart the clock.
//! - **a deadman**: the connection that switched the output on owns the emission; when it
//!   closes (the client process died: the kernel closes its sockets) or sends nothing for
//!   [`Config::deadman_s`] (the PC hung, lost power, or the network dropped), the output
//!   goes off. `stop` is accepted from any connection.
//! - **a duty ceiling** ([`Config::duty_max_pct`]) and the reference client's frequency
//!   limit (290 Hz); `start` only arms at duty 0, `set_pwm` needs a `start` first.
//!
//! Every switch-off the daemon decides on its own is an [`Event`] and is reported in the
//! next `status` reply's `off_reason`.

use crate::laser_proto::{Reply, Request, DAEMON_PROTOCOL, MAX_REPLY};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The highest PWM frequency accepted (Hz): the reference client refuses more.
pub const FREQ_MAX_HZ: f64 = 290.0;
/// How often the supervisor checks the deadman and the on-time limit.
pub const TICK: Duration = Duration::from_millis(1);

/// The daemon's limits.
#[derive(Clone, Debug)]
pub struct Config {
    /// The owner of an emission must send a request at least this often (s).
    pub deadman_s: f64,
    /// The longest emission (s): the cap of every `set_pwm`, and its limit when the
    /// request names none.
    pub max_on_s: f64,
    /// The highest duty cycle accepted (%).
    pub duty_max_pct: f64,
    /// A request must be complete this long after its first byte.
    pub request_deadline: Duration,
    /// A connection that sends nothing for this long is closed (unless it owns an
    /// emission, which the deadman ends first).
    pub idle_timeout: Duration,
    /// Most connections served at once; more are closed at once.
    pub max_sessions: usize,
    /// Let an emission outlive its connection (the reference client opens one
    /// connection per request): the on-time limit alone ends it. Off by default.
    pub allow_one_shot_clients: bool,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            deadman_s: 0.25,
            max_on_s: 2.0,
            duty_max_pct: 100.0,
            request_deadline: Duration::from_millis(500),
            idle_timeout: Duration::from_secs(120),
            max_sessions: 16,
            allow_one_shot_clients: false,
        }
    }
}

impl Config {
    /// Checks the limits are usable.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |name: &str, v: f64, max: f64| {
            if v.is_finite() && v > 0.0 && v <= max {
                Ok(())
            } else {
                Err(format!("{name} = {v}: must be in (0, {max}]"))
            }
        };
        pos("deadman_s", self.deadman_s, 10.0)?;
        pos("max_on_s", self.max_on_s, 60.0)?;
        pos("duty_max_pct", self.duty_max_pct, 100.0)
    }
}

/// The PWM output that gates the laser.
pub trait PwmOutput: Send {
    /// Drives the output at `duty_pct` (%) and `frequency_hz`.
    fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()>;
    /// Output off (duty 0). Called often; must be idempotent.
    fn off(&mut self) -> std::io::Result<()>;
    /// What it is, for the log.
    fn describe(&self) -> String;
}

/// An output that only remembers what it was told (tests, and `rats-laserd --sim`).
#[derive(Clone, Default)]
pub struct MemoryOutput {
    /// The current `(duty %, frequency Hz)`.
    pub state: Arc<Mutex<(f64, f64)>>,
}

impl PwmOutput for MemoryOutput {
    fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()> {
        *self.state.lock().unwrap_or_else(|p| p.into_inner()) = (duty_pct, frequency_hz);
        Ok(())
    }
    fn off(&mut self) -> std::io::Result<()> {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).0 = 0.0;
        Ok(())
    }
    fn describe(&self) -> String {
        "simulated output (memory)".into()
    }
}

/// The Raspberry Pi's hardware PWM through `rppal` (feature `gpio`, Linux only).
#[cfg(all(feature = "gpio", target_os = "linux"))]
pub mod gpio {
    use super::PwmOutput;
    use rppal::pwm::{Channel, Polarity, Pwm};

    /// A hardware PWM channel (`Pwm0` = GPIO 18, `Pwm1` = GPIO 19 with the usual overlay).
    pub struct HardwarePwm {
        pwm: Pwm,
        channel: u8,
    }

    impl HardwarePwm {
        /// Opens the channel with the output disabled.
        pub fn open(channel: u8) -> std::io::Result<Self> {
            let ch = match channel {
                0 => Channel::Pwm0,
                1 => Channel::Pwm1,
                c => return Err(std::io::Error::other(format!("PWM channel {c}: must be 0 or 1"))),
            };
            let pwm = Pwm::with_frequency(ch, 100.0, 0.0, Polarity::Normal, false).map_err(std::io::Error::other)?;
            Ok(HardwarePwm { pwm, channel })
        }
    }

    impl PwmOutput for HardwarePwm {
        fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()> {
            self.pwm
                .set_frequency(frequency_hz, duty_pct / 100.0)
                .and_then(|_| self.pwm.enable())
                .map_err(std::io::Error::other)
        }
        fn off(&mut self) -> std::io::Result<()> {
            // Duty 0 first (the output low even if disabling fails), then disable.
            let a = self.pwm.set_duty_cycle(0.0);
            let b = self.pwm.disable();
            a.and(b).map_err(std::io::Error::other)
        }
        fn describe(&self) -> String {
            format!("Raspberry Pi hardware PWM channel {}", self.channel)
        }
    }
}

/// Something the daemon did on its own, or a request it served.
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    /// Seconds since the daemon started.
    pub t_s: f64,
    /// `"off"` (the daemon switched the output off on its own), `"on"`, `"stop"`,
    /// `"refused"`, `"output_error"`, `"start"`, `"shutdown"`.
    pub kind: &'static str,
    /// What happened, in words, with the figures.
    pub detail: String,
}

impl Event {
    /// One JSON line (the binary prints these).
    pub fn to_json(&self) -> String {
        serde_json::json!({"t_s": self.t_s, "event": self.kind, "detail": self.detail}).to_string()
    }
}

/// Where events go.
pub type EventSink = Arc<dyn Fn(&Event) + Send + Sync>;

/// What to do with a reply (the simulated rig's fault injection; the binary always sends).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Delivery {
    /// Send it.
    Send,
    /// Apply the request, never answer (the connection stays open).
    Silent,
    /// Apply, answer bytes that are not a reply.
    Garbage,
    /// Apply, answer one byte every 50 ms.
    Trickle,
}

/// Called with each request before it is applied (the simulated rig records requests
/// and injects faults through it).
pub type RequestHook = Arc<dyn Fn(&Request) -> Delivery + Send + Sync>;

struct Emission {
    owner: u64,
    since: Instant,
    until: Instant,
}

struct State {
    out: Box<dyn PwmOutput>,
    armed: bool,
    duty: f64,
    freq: f64,
    emission: Option<Emission>,
    off_reason: Option<String>,
    /// Last request time of each open connection.
    seen: HashMap<u64, Instant>,
    /// The output failed to switch off: retried every tick until it does.
    off_pending: bool,
}

impl Drop for State {
    fn drop(&mut self) {
        let _ = self.out.off();
    }
}

struct Inner {
    cfg: Config,
    state: Mutex<State>,
    t0: Instant,
    events: EventSink,
    hook: Option<RequestHook>,
    quit: AtomicBool,
    next_id: AtomicU64,
    open: AtomicUsize,
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn event(&self, kind: &'static str, detail: String) {
        (self.events)(&Event {
            t_s: self.t0.elapsed().as_secs_f64(),
            kind,
            detail,
        });
    }

    /// Output off, state cleared; `reason` is recorded when the daemon decided it.
    fn off(&self, st: &mut State, kind: &'static str, reason: Option<String>) {
        let was_on = st.emission.take();
        st.armed = false;
        st.duty = 0.0;
        match st.out.off() {
            Ok(()) => st.off_pending = false,
            Err(e) => {
                st.off_pending = true;
                self.event(
                    "output_error",
                    format!("switching the output off failed: {e} (retrying)"),
                );
            }
        }
        if let Some(r) = reason {
            let on_for = was_on.map(|e| e.since.elapsed().as_secs_f64());
            self.event(
                kind,
                format!(
                    "{r}{}",
                    on_for
                        .map(|s| format!("; the laser had been on for {s:.4} s"))
                        .unwrap_or_default()
                ),
            );
            st.off_reason = Some(r);
        }
    }

    fn status(&self, st: &State) -> Reply {
        Reply {
            running: Some(st.armed),
            duty_cycle: Some(st.duty),
            frequency: Some(st.freq),
            daemon: Some(DAEMON_PROTOCOL.into()),
            deadman_s: Some(self.cfg.deadman_s),
            max_on_s: Some(self.cfg.max_on_s),
            duty_max_pct: Some(self.cfg.duty_max_pct),
            off_reason: st.off_reason.clone(),
            ..Reply::ok()
        }
    }

    fn apply(&self, id: u64, r: &Request) -> Reply {
        let mut st = self.lock();
        st.seen.insert(id, Instant::now());
        let refuse = |st: &mut State, why: String| {
            self.event("refused", format!("{} from connection {id}: {why}", r.action()));
            let _ = st;
            Reply::error(why)
        };
        match *r {
            Request::Start { duty_cycle } => {
                if duty_cycle != 0.0 {
                    return refuse(
                        &mut st,
                        format!("start arms at duty 0 only (got {duty_cycle}); set_pwm sets the duty"),
                    );
                }
                if st.emission.is_some() {
                    return refuse(&mut st, "start while emitting: send stop first".into());
                }
                st.armed = true;
                st.duty = 0.0;
                st.off_reason = None;
                if let Err(e) = st.out.off() {
                    return refuse(&mut st, format!("output error: {e}"));
                }
                Reply::ok()
            }
            Request::SetPwm {
                duty_cycle,
                frequency,
                max_on_s,
            } => {
                if !st.armed {
                    return refuse(&mut st, "set_pwm before start".into());
                }
                if !(duty_cycle.is_finite() && (0.0..=self.cfg.duty_max_pct).contains(&duty_cycle)) {
                    return refuse(
                        &mut st,
                        format!(
                            "duty_cycle {duty_cycle} outside [0, {}] (the daemon's duty ceiling)",
                            self.cfg.duty_max_pct
                        ),
                    );
                }
                if !(frequency.is_finite() && frequency > 0.0 && frequency <= FREQ_MAX_HZ) {
                    return refuse(&mut st, format!("frequency {frequency} outside (0, {FREQ_MAX_HZ}] Hz"));
                }
                let cap = self.cfg.max_on_s;
                let limit = match max_on_s {
                    None => cap,
                    Some(m) if m.is_finite() && m > 0.0 && m <= cap => m,
                    Some(m) => {
                        return refuse(
                            &mut st,
                            format!("max_on_s {m} outside (0, {cap}] s (the daemon's longest emission)"),
                        )
                    }
                };
                if let Some(owner) = st.emission.as_ref().map(|e| e.owner).filter(|o| *o != id) {
                    return refuse(&mut st, format!("the emission belongs to connection {owner}"));
                }
                if duty_cycle == 0.0 {
                    self.off(&mut st, "stop", None);
                    st.armed = true;
                    st.freq = frequency;
                    return Reply::ok();
                }
                if let Err(e) = st.out.set(duty_cycle, frequency) {
                    self.off(&mut st, "off", Some(format!("output error on set_pwm: {e}")));
                    return Reply::error(format!("output error: {e}"));
                }
                let now = Instant::now();
                let (since, until) = match &st.emission {
                    // The clock runs from the emission's start: no extension by re-sending.
                    Some(e) => (e.since, e.until.min(e.since + secs(limit))),
                    None => (now, now + secs(limit)),
                };
                st.emission = Some(Emission {
                    owner: id,
                    since,
                    until,
                });
                st.duty = duty_cycle;
                st.freq = frequency;
                self.event(
                    "on",
                    format!("duty {duty_cycle} % at {frequency} Hz for at most {limit} s, owner connection {id}"),
                );
                Reply::ok()
            }
            Request::Stop => {
                let was = st.emission.as_ref().map(|e| e.since.elapsed().as_secs_f64());
                self.off(&mut st, "stop", None);
                if let Some(s) = was {
                    self.event("stop", format!("stop from connection {id} after {s:.4} s on"));
                }
                Reply::ok()
            }
            Request::Status | Request::Keepalive => self.status(&st),
        }
    }

    /// The supervisor's check: on-time, deadman, owner gone, pending off.
    fn supervise(&self) {
        let mut st = self.lock();
        if st.off_pending {
            self.off(&mut st, "off", None);
        }
        let Some(e) = &st.emission else { return };
        let now = Instant::now();
        let reason = if now >= e.until {
            Some(format!(
                "on-time limit: {:.4} s since the emission started",
                e.since.elapsed().as_secs_f64()
            ))
        } else {
            match st.seen.get(&e.owner) {
                Some(t) if now.duration_since(*t).as_secs_f64() > self.cfg.deadman_s => Some(format!(
                    "deadman: no request from owner connection {} for {:.4} s (limit {} s)",
                    e.owner,
                    now.duration_since(*t).as_secs_f64(),
                    self.cfg.deadman_s
                )),
                None if !self.cfg.allow_one_shot_clients => Some(format!("owner connection {} closed", e.owner)),
                _ => None,
            }
        };
        if let Some(r) = reason {
            self.off(&mut st, "off", Some(r));
        }
    }

    fn closed(&self, id: u64, why: &str) {
        let mut st = self.lock();
        st.seen.remove(&id);
        let owner = st.emission.as_ref().is_some_and(|e| e.owner == id);
        if owner && !self.cfg.allow_one_shot_clients {
            self.off(&mut st, "off", Some(format!("owner connection {id} closed ({why})")));
        }
    }
}

fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s).unwrap_or(Duration::MAX)
}

/// A running daemon. Dropping it (or [`Daemon::shutdown`]) switches the output off and
/// stops its threads.
pub struct Daemon {
    inner: Arc<Inner>,
    addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
}

impl Daemon {
    /// Switches `out` off, then serves `listener` with the limits of `cfg`.
    pub fn start(
        listener: TcpListener,
        cfg: Config,
        mut out: Box<dyn PwmOutput>,
        events: EventSink,
        hook: Option<RequestHook>,
    ) -> std::io::Result<Daemon> {
        cfg.validate().map_err(std::io::Error::other)?;
        out.off()?;
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let inner = Arc::new(Inner {
            state: Mutex::new(State {
                out,
                armed: false,
                duty: 0.0,
                freq: 0.0,
                emission: None,
                off_reason: None,
                seen: HashMap::new(),
                off_pending: false,
            }),
            cfg,
            t0: Instant::now(),
            events,
            hook,
            quit: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            open: AtomicUsize::new(0),
        });
        {
            let st = inner.lock();
            inner.event(
                "start",
                format!(
                    "serving {addr} with {}; output off; deadman {} s, max on {} s, duty ≤ {} %{}",
                    st.out.describe(),
                    inner.cfg.deadman_s,
                    inner.cfg.max_on_s,
                    inner.cfg.duty_max_pct,
                    if inner.cfg.allow_one_shot_clients {
                        ", one-shot clients allowed"
                    } else {
                        ""
                    }
                ),
            );
        }
        let sup = {
            let inner = inner.clone();
            std::thread::spawn(move || {
                while !inner.quit.load(Ordering::SeqCst) {
                    inner.supervise();
                    std::thread::sleep(TICK);
                }
            })
        };
        let acc = {
            let inner = inner.clone();
            std::thread::spawn(move || {
                while !inner.quit.load(Ordering::SeqCst) {
                    match listener.accept() {
                        Ok((s, peer)) => {
                            if inner.open.load(Ordering::SeqCst) >= inner.cfg.max_sessions {
                                let _ = s.shutdown(Shutdown::Both);
                                continue;
                            }
                            let id = inner.next_id.fetch_add(1, Ordering::SeqCst);
                            inner.open.fetch_add(1, Ordering::SeqCst);
                            let inner = inner.clone();
                            std::thread::spawn(move || {
                                let why = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                    session(&inner, id, s, peer)
                                }))
                                .unwrap_or_else(|_| "session thread panicked".into());
                                inner.closed(id, &why);
                                inner.open.fetch_sub(1, Ordering::SeqCst);
                            });
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(2)),
                    }
                }
            })
        };
        Ok(Daemon {
            inner,
            addr,
            threads: vec![sup, acc],
        })
    }

    /// The address it serves.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Whether the output is on now (duty > 0), as the daemon drove it.
    pub fn emitting(&self) -> bool {
        self.inner.lock().emission.is_some()
    }

    /// Output off, threads stopped.
    pub fn shutdown(&mut self, why: &str) {
        if self.inner.quit.swap(true, Ordering::SeqCst) {
            return;
        }
        {
            let mut st = self.inner.lock();
            self.inner
                .off(&mut st, "shutdown", Some(format!("daemon shut down: {why}")));
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.shutdown("dropped");
    }
}

/// Serves one connection until it closes; returns why it ended.
fn session(inner: &Inner, id: u64, mut s: TcpStream, peer: SocketAddr) -> String {
    let _ = s.set_nonblocking(false);
    let _ = s.set_nodelay(true);
    let _ = s.set_read_timeout(Some(Duration::from_millis(5)));
    let _ = s.set_write_timeout(Some(Duration::from_secs(1)));
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 1024];
    let mut first_byte: Option<Instant> = None;
    let mut last = Instant::now();
    loop {
        if inner.quit.load(Ordering::SeqCst) {
            return "daemon shutting down".into();
        }
        // Every whole request in the buffer, in order.
        loop {
            let start = buf.iter().position(|b| !b.is_ascii_whitespace()).unwrap_or(buf.len());
            buf.drain(..start);
            if buf.is_empty() {
                first_byte = None;
                break;
            }
            let mut it = serde_json::Deserializer::from_slice(&buf).into_iter::<Request>();
            let req = match it.next() {
                Some(Ok(r)) => r,
                Some(Err(e)) if e.is_eof() && buf.len() <= MAX_REPLY * 4 => break,
                Some(Err(e)) => {
                    let _ = s.write_all(&Reply::error(format!("bad request from {peer}: {e}")).encode());
                    return format!("bad request: {e}");
                }
                None => break,
            };
            let used = it.byte_offset();
            buf.drain(..used);
            first_byte = (!buf.is_empty()).then(Instant::now);
            let delivery = inner.hook.as_ref().map(|h| h(&req)).unwrap_or(Delivery::Send);
            let reply = inner.apply(id, &req).encode();
            let bytes = match delivery {
                Delivery::Send => reply,
                Delivery::Silent => continue,
                Delivery::Garbage => b"\x00\x17ok?{".to_vec(),
                Delivery::Trickle => {
                    for b in reply {
                        if inner.quit.load(Ordering::SeqCst) || s.write_all(&[b]).is_err() {
                            return "closed while trickling".into();
                        }
                        std::thread::sleep(Duration::from_millis(50));
                    }
                    continue;
                }
            };
            if let Err(e) = s.write_all(&bytes) {
                return format!("write failed: {e}");
            }
        }
        match s.read(&mut chunk) {
            Ok(0) => return "closed by the client".into(),
            Ok(n) => {
                first_byte.get_or_insert_with(Instant::now);
                last = Instant::now();
                buf.extend_from_slice(&chunk[..n]);
            }
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                if first_byte.is_some_and(|t| t.elapsed() > inner.cfg.request_deadline) {
                    let _ = s.write_all(&Reply::error("request incomplete at the deadline").encode());
                    return "request incomplete at the deadline".into();
                }
                let owns = inner.lock().emission.as_ref().is_some_and(|e| e.owner == id);
                if !owns && last.elapsed() > inner.cfg.idle_timeout {
                    return "idle".into();
                }
            }
            Err(e) => return format!("read failed: {e}"),
        }
    }
}

/// Switches `out` off once (`rats-laserd --off`).
pub fn force_off(out: &mut dyn PwmOutput) -> std::io::Result<()> {
    out.off()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::devices::{Laser, PiLaser};

    fn daemon(cfg: Config) -> (Daemon, MemoryOutput, Arc<Mutex<Vec<Event>>>) {
        let out = MemoryOutput::default();
        out.state.lock().unwrap().0 = 55.0; // left on by a previous run
        let ev = Arc::new(Mutex::new(Vec::new()));
        let e2 = ev.clone();
        let d = Daemon::start(
            TcpListener::bind("127.0.0.1:0").unwrap(),
            cfg,
            Box::new(out.clone()),
            Arc::new(move |e: &Event| e2.lock().unwrap().push(e.clone())),
            None,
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
        assert!(ev
            .lock()
            .unwrap()
            .iter()
            .any(|e| e.kind == "off" && e.detail.contains("deadman")));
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
        let (mut d, out, _) = daemon(Config::default());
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
}
