//! The laser daemon: what runs on the laser's Raspberry Pi and keeps the laser off
//! whatever happens to the PC that drives it. The binary is `rats-laserd`
//! (`hardware/src/bin/rats-laserd.rs`); the simulated rig runs this same code on a thread
//! with a simulated output, so the tests exercise what runs on the Pi.
//!
//! It speaks the SPEC §10 JSON-over-TCP protocol ([`crate::laser_proto`]: requests framed
//! the reference client's way — one JSON object, no newline, one or more per connection —
//! replies of at most 1024 bytes) and enforces, on its own:
//! - **off at start, off on exit**: the output is switched off before the port opens, when
//!   the daemon is shut down or dropped, and (in the binary) on every catchable signal.
//!   SIGKILL cannot be caught: `rats-laserd --off` switches the output off and exits, for
//!   a service manager's stop hook (`ExecStopPost=`).
//! - **a maximum on-time**: an emission ends `max_on_s` after it started (the client sends
//!   its exposure with `set_pwm`; without it, and never more than, [`Config::max_on_s`]).
//!   A `set_pwm` while emitting does not restart the clock.
//! - **a deadman**: the connection that armed the output (`start`) owns it and the
//!   emission; when it closes (the client process died: the kernel closes its sockets) or
//!   sends no request for [`Config::deadman_s`] (the PC hung, lost power, or the network
//!   dropped), the output goes off. `stop` is accepted from any connection.
//! - **who may fire** ([`auth`]): with a key, `start`, `set_pwm` and `ack` must carry an
//!   HMAC over the connection's nonce, so only the holder of rig.toml's key can switch the
//!   laser on, and a request seen on the wire cannot be replayed; peers outside
//!   [`Config::allow`] are closed at once. Without a key (a plain setup, the reference
//!   client) anyone who reaches the port may fire: the daemon says so at start.
//! - **a minimum off time** between emissions ([`Config::min_off_s`]), a duty ceiling
//!   ([`Config::duty_max_pct`]) and the reference client's frequency limit (290 Hz);
//!   `start` only arms at duty 0, `set_pwm` needs a `start` on the same connection.
//! - **a stop path nobody can starve**: [`Config::reserved_sessions`] connections beyond
//!   the [`Config::max_sessions`] (and the per-peer limit) serve `stop` and `status`
//!   only, one request each; bytes that are not a whole request (whitespace) do not keep a
//!   connection alive.
//! - **an output that failed to switch off is not reported as off**: `stop` answers an
//!   error, `status` says running at the last duty, and the supervisor retries every tick.
//!
//! Every switch-off the daemon decides on its own is an [`Event`] and is reported in
//! `status`'s `off_reason` until the emission's owner sends `ack`. Events go through a
//! bounded queue to their sink on a thread of their own: a sink that blocks (a stdout
//! nobody drains) never holds the daemon's state, its supervisor, or a `stop`.

pub use crate::laser_auth as auth;
mod conn;
mod output;
mod requests;

pub use conn::RESTRICTED_IDLE;
#[cfg(all(feature = "gpio", target_os = "linux"))]
pub use output::gpio;
pub use output::{MemoryOutput, PwmOutput};

use crate::laser_proto::{Reply, Request, DAEMON_PROTOCOL};
use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The highest PWM frequency accepted (Hz): the reference client refuses more.
pub const FREQ_MAX_HZ: f64 = 290.0;
/// How often the supervisor checks the deadman and the on-time limit.
pub const TICK: Duration = Duration::from_millis(1);
/// Events queued for the sink before new ones are counted as dropped.
pub const EVENT_QUEUE: usize = 4096;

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
    /// The shortest time between the end of one emission and the start of the next (s).
    pub min_off_s: f64,
    /// A request must be complete this long after its first byte.
    pub request_deadline: Duration,
    /// A connection that sends no request for this long is closed (unless it owns an
    /// emission, which the deadman ends first).
    pub idle_timeout: Duration,
    /// Most connections served at once with every action.
    pub max_sessions: usize,
    /// Connections from one peer address served at once with every action.
    pub max_per_peer: usize,
    /// Connections beyond those limits that still serve one `stop` or `status`.
    pub reserved_sessions: usize,
    /// Let an emission outlive its connection, and `set_pwm` come on another connection
    /// than `start` (the reference client opens one connection per request): the
    /// on-time limit alone ends it. Off by default.
    pub allow_one_shot_clients: bool,
    /// The shared key: `start`, `set_pwm` and `ack` must prove it. `None`: anyone who
    /// reaches the port may fire (said at start).
    pub key: Option<auth::Key>,
    /// Peers served; empty: any.
    pub allow: Vec<IpAddr>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            deadman_s: 0.25,
            max_on_s: 2.0,
            duty_max_pct: 100.0,
            min_off_s: 0.1,
            request_deadline: Duration::from_millis(500),
            idle_timeout: Duration::from_secs(120),
            max_sessions: 16,
            max_per_peer: 8,
            reserved_sessions: 4,
            allow_one_shot_clients: false,
            key: None,
            allow: Vec::new(),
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
        pos("duty_max_pct", self.duty_max_pct, 100.0)?;
        if !(self.min_off_s.is_finite() && (0.0..=10.0).contains(&self.min_off_s)) {
            return Err(format!("min_off_s = {}: must be in [0, 10]", self.min_off_s));
        }
        if self.max_sessions == 0 || self.reserved_sessions == 0 || self.max_per_peer == 0 {
            return Err("max_sessions, max_per_peer and reserved_sessions must each be at least 1".into());
        }
        Ok(())
    }
}

/// Something the daemon did on its own, or a request it served.
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    /// Seconds since the daemon started.
    pub t_s: f64,
    /// `"off"` (the daemon switched the output off on its own), `"on"`, `"stop"`,
    /// `"refused"`, `"output_error"`, `"start"`, `"shutdown"`, `"fatal"`, `"warning"`,
    /// `"dropped"` (events the sink could not take).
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

/// Where events go (called on the daemon's event thread, never with its state held).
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

/// What the daemon calls besides its output.
#[derive(Clone)]
pub struct Hooks {
    /// Where events go.
    pub events: EventSink,
    /// Called with each request (fault injection).
    pub request: Option<RequestHook>,
    /// Called after every supervisor tick that checked the limits (the binary feeds the
    /// service manager's watchdog from it: a supervisor that hangs or dies stops it).
    pub tick: Option<Arc<dyn Fn() + Send + Sync>>,
}

impl Hooks {
    /// Events to `events`, nothing else.
    pub fn events(events: EventSink) -> Hooks {
        Hooks {
            events,
            request: None,
            tick: None,
        }
    }
}

struct Emission {
    owner: u64,
    since: Instant,
    until: Instant,
}

/// A connection the daemon serves.
struct Peer {
    seen: Instant,
    nonce: String,
}

/// Why the daemon last switched off on its own, kept until acknowledged.
struct Cutoff {
    reason: String,
    owner: Option<u64>,
}

struct State {
    out: Box<dyn PwmOutput>,
    /// The connection whose `start` armed the output.
    armed_by: Option<u64>,
    duty: f64,
    freq: f64,
    emission: Option<Emission>,
    cutoff: Option<Cutoff>,
    peers: HashMap<u64, Peer>,
    /// The output failed to switch off (the error): retried every tick until it does.
    off_pending: Option<String>,
    /// When the last emission ended.
    last_off: Option<Instant>,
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
    events: SyncSender<Event>,
    dropped: AtomicU64,
    hook: Option<RequestHook>,
    quit: AtomicBool,
    next_id: AtomicU64,
    /// Open connections: all, and per peer address.
    open: Mutex<conn::Slots>,
    fatal: Mutex<Option<String>>,
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues an event; never waits (a full queue counts the event as dropped).
    fn event(&self, kind: &'static str, detail: String) {
        let e = Event {
            t_s: self.t0.elapsed().as_secs_f64(),
            kind,
            detail,
        };
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = self.events.try_send(e) {
            self.dropped.fetch_add(1, Ordering::SeqCst);
        }
    }

    /// Output off, state cleared; `reason` is recorded when the daemon decided it. When
    /// the output fails to switch off, the duty is kept (the laser may still be on) and
    /// the error returned.
    fn off(&self, st: &mut State, kind: &'static str, reason: Option<String>) -> Result<(), String> {
        let was_on = st.emission.take();
        st.armed_by = None;
        if was_on.is_some() {
            st.last_off = Some(Instant::now());
        }
        let result = match st.out.off() {
            Ok(()) => {
                st.duty = 0.0;
                st.off_pending = None;
                Ok(())
            }
            Err(e) => {
                let msg = format!("switching the output off failed: {e}");
                if st.off_pending.is_none() {
                    self.event("output_error", format!("{msg} (retrying every tick)"));
                }
                st.off_pending = Some(msg.clone());
                Err(msg)
            }
        };
        if let Some(r) = reason {
            let on_for = was_on.as_ref().map(|e| e.since.elapsed().as_secs_f64());
            self.event(
                kind,
                format!(
                    "{r}{}",
                    on_for
                        .map(|s| format!("; the laser had been on for {s:.4} s"))
                        .unwrap_or_default()
                ),
            );
            st.cutoff = Some(Cutoff {
                reason: r,
                owner: was_on.map(|e| e.owner),
            });
        }
        result
    }

    fn status(&self, st: &State) -> Reply {
        let pending = st.off_pending.is_some();
        Reply {
            // An output that did not switch off is running at its last duty, for all we know.
            running: Some(st.armed_by.is_some() || st.emission.is_some() || pending),
            duty_cycle: Some(st.duty),
            frequency: Some(st.freq),
            daemon: Some(DAEMON_PROTOCOL.into()),
            deadman_s: Some(self.cfg.deadman_s),
            max_on_s: Some(self.cfg.max_on_s),
            duty_max_pct: Some(self.cfg.duty_max_pct),
            off_reason: match (&st.off_pending, &st.cutoff) {
                (Some(p), _) => Some(p.clone()),
                (None, Some(c)) => Some(c.reason.clone()),
                (None, None) => None,
            },
            auth: Some(if self.cfg.key.is_some() { "hmac-sha256" } else { "none" }.into()),
            ..Reply::ok()
        }
    }

    /// Applies one request from connection `id`; `raw` is the request as parsed (for its
    /// proof), `restricted` whether the connection is beyond the session limits.
    fn apply(&self, id: u64, r: &Request, raw: &serde_json::Value, restricted: bool) -> Reply {
        let mut st = self.lock();
        let nonce = match st.peers.get_mut(&id) {
            Some(p) => {
                p.seen = Instant::now();
                p.nonce.clone()
            }
            None => String::new(),
        };
        let reply = self.apply_locked(&mut st, id, r, raw, restricted, &nonce);
        // A request that had to prove the key uses its nonce up, accepted or not.
        if r.needs_auth() {
            if let Some(p) = st.peers.get_mut(&id) {
                p.nonce = auth::nonce();
            }
        }
        Reply {
            nonce: st.peers.get(&id).map(|p| p.nonce.clone()),
            ..reply
        }
    }

    /// The supervisor's check: on-time, deadman, owner gone, pending off.
    fn supervise(&self) {
        let mut st = self.lock();
        if st.off_pending.is_some() {
            let _ = self.off(&mut st, "off", None);
        }
        let Some(e) = &st.emission else { return };
        let now = Instant::now();
        let reason = if now >= e.until {
            Some(format!(
                "on-time limit: {:.4} s since the emission started",
                e.since.elapsed().as_secs_f64()
            ))
        } else {
            match st.peers.get(&e.owner) {
                Some(p) if now.duration_since(p.seen).as_secs_f64() > self.cfg.deadman_s => Some(format!(
                    "deadman: no request from owner connection {} for {:.4} s (limit {} s)",
                    e.owner,
                    now.duration_since(p.seen).as_secs_f64(),
                    self.cfg.deadman_s
                )),
                None if !self.cfg.allow_one_shot_clients => Some(format!("owner connection {} closed", e.owner)),
                _ => None,
            }
        };
        if let Some(r) = reason {
            let _ = self.off(&mut st, "off", Some(r));
        }
    }

    fn opened(&self, id: u64) {
        self.lock().peers.insert(
            id,
            Peer {
                seen: Instant::now(),
                nonce: auth::nonce(),
            },
        );
    }

    fn closed(&self, id: u64, why: &str) {
        let mut st = self.lock();
        st.peers.remove(&id);
        let owner = st.emission.as_ref().is_some_and(|e| e.owner == id);
        if owner && !self.cfg.allow_one_shot_clients {
            let _ = self.off(&mut st, "off", Some(format!("owner connection {id} closed ({why})")));
        } else if st.armed_by == Some(id) && st.emission.is_none() && !self.cfg.allow_one_shot_clients {
            st.armed_by = None;
        }
    }

    /// The supervisor died: output off (through a poisoned lock too), serving stops.
    fn die(&self, why: String) {
        let off = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let mut st = self.lock();
            let _ = self.off(&mut st, "fatal", Some(why.clone()));
        }));
        if off.is_err() {
            self.event("fatal", "switching the output off after the panic panicked too".into());
        }
        *self.fatal.lock().unwrap_or_else(|p| p.into_inner()) = Some(why);
        self.quit.store(true, Ordering::SeqCst);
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
    sink: Option<JoinHandle<()>>,
}

/// How long a shutdown waits for the event sink to take the last events.
pub const SINK_DRAIN: Duration = Duration::from_millis(500);

impl Daemon {
    /// Switches `out` off, then serves `listener` with the limits of `cfg`.
    pub fn start(
        listener: TcpListener,
        cfg: Config,
        mut out: Box<dyn PwmOutput>,
        hooks: Hooks,
    ) -> std::io::Result<Daemon> {
        cfg.validate().map_err(std::io::Error::other)?;
        out.off()?;
        let addr = listener.local_addr()?;
        let (tx, rx) = sync_channel::<Event>(EVENT_QUEUE);
        let describe = out.describe();
        let inner = Arc::new(Inner {
            state: Mutex::new(State {
                out,
                armed_by: None,
                duty: 0.0,
                freq: 0.0,
                emission: None,
                cutoff: None,
                peers: HashMap::new(),
                off_pending: None,
                last_off: None,
            }),
            cfg,
            t0: Instant::now(),
            events: tx,
            dropped: AtomicU64::new(0),
            hook: hooks.request,
            quit: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            open: Mutex::new(conn::Slots::default()),
            fatal: Mutex::new(None),
        });
        let c = &inner.cfg;
        inner.event(
            "start",
            format!(
                "serving {addr} with {describe}; output off; deadman {} s, max on {} s, min off {} s, duty ≤ {} %; {}; {}{}",
                c.deadman_s,
                c.max_on_s,
                c.min_off_s,
                c.duty_max_pct,
                match &c.key {
                    Some(k) => format!("start/set_pwm/ack authenticated (key fingerprint {})", k.fingerprint()),
                    None => "no key".into(),
                },
                if c.allow.is_empty() {
                    "any peer".to_string()
                } else {
                    format!("peers {:?}", c.allow)
                },
                if c.allow_one_shot_clients {
                    ", one-shot clients allowed"
                } else {
                    ""
                }
            ),
        );
        if c.key.is_none() {
            inner.event(
                "warning",
                format!("no key: anyone who can reach {addr} can switch the laser on (degraded mode; give --key-file)"),
            );
        }
        // The sink's thread is joined at shutdown for a bounded time only: a sink that
        // blocks must not hold a shutdown, one that works must not lose the last events.
        let sink = {
            let (inner, events) = (inner.clone(), hooks.events);
            std::thread::spawn(move || {
                use std::sync::mpsc::RecvTimeoutError;
                let mut reported = 0;
                loop {
                    match rx.recv_timeout(Duration::from_millis(50)) {
                        Ok(e) => events(&e),
                        Err(RecvTimeoutError::Timeout) if inner.quit.load(Ordering::SeqCst) => break,
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => break,
                    }
                    let d = inner.dropped.load(Ordering::SeqCst);
                    if d > reported {
                        events(&Event {
                            t_s: inner.t0.elapsed().as_secs_f64(),
                            kind: "dropped",
                            detail: format!("{} events dropped: the sink could not keep up", d - reported),
                        });
                        reported = d;
                    }
                }
                while let Ok(e) = rx.try_recv() {
                    events(&e);
                }
            })
        };
        let sup = {
            let (inner, tick) = (inner.clone(), hooks.tick);
            std::thread::spawn(move || {
                while !inner.quit.load(Ordering::SeqCst) {
                    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| inner.supervise())) {
                        Ok(()) => {
                            if let Some(t) = &tick {
                                t();
                            }
                        }
                        Err(p) => {
                            let msg = p
                                .downcast_ref::<&str>()
                                .map(|s| s.to_string())
                                .or_else(|| p.downcast_ref::<String>().cloned())
                                .unwrap_or_default();
                            inner.die(format!("the supervisor panicked ({msg}): output off, serving stopped"));
                            return;
                        }
                    }
                    std::thread::sleep(TICK);
                }
            })
        };
        let acc = {
            let inner = inner.clone();
            std::thread::spawn(move || conn::accept_loop(&inner, listener))
        };
        Ok(Daemon {
            inner,
            addr,
            threads: vec![sup, acc],
            sink: Some(sink),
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

    /// Why the daemon stopped serving on its own (its supervisor died), if it did.
    pub fn fatal(&self) -> Option<String> {
        self.inner.fatal.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Output off, threads stopped.
    pub fn shutdown(&mut self, why: &str) {
        if !self.inner.quit.swap(true, Ordering::SeqCst) {
            let mut st = self.inner.lock();
            let _ = self
                .inner
                .off(&mut st, "shutdown", Some(format!("daemon shut down: {why}")));
        } else {
            // Already quitting (a fatal error): the output off once more all the same.
            let _ = self.inner.lock().out.off();
        }
        // The accept loop blocks in accept(): a connection of our own wakes it.
        let mut wake = self.addr;
        if wake.ip().is_unspecified() {
            wake.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
        }
        let _ = std::net::TcpStream::connect_timeout(&wake, Duration::from_millis(200));
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Some(sink) = self.sink.take() {
            let t0 = Instant::now();
            while !sink.is_finished() && t0.elapsed() < SINK_DRAIN {
                std::thread::sleep(Duration::from_millis(1));
            }
            if sink.is_finished() {
                let _ = sink.join();
            }
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.shutdown("dropped");
    }
}

/// Switches `out` off once (`rats-laserd --off`).
pub fn force_off(out: &mut dyn PwmOutput) -> std::io::Result<()> {
    out.off()
}

#[cfg(test)]
mod tests;
