//! Device traits and the clients that speak to real (or simulated) devices over real
//! transports: TCP for the UR controller and the laser's Pi, a serial line for the OCT.

use crate::error::{HwError, Result};
use crate::laser_proto::{Reply, Request, MAX_REPLY};
use crate::lumedica_proto::{Command, Event, LineBuffer};
use crate::rtde::{Codec, Packet, Recipe, RobotState, Side, OUTPUTS, PROTOCOL_VERSION};
use crate::urscript::Script;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The robot arm.
pub trait Arm: Send {
    /// The latest state the controller reported; an error when the stream is lost,
    /// stale, or the values are not finite.
    fn state(&mut self) -> Result<RobotState>;
    /// Starts a linear move to a UR pose (m, rotation vector); returns at once.
    fn move_linear(&mut self, pose: [f64; 6], speed_m_s: f64, accel_m_s2: f64) -> Result<String>;
    /// Decelerates to a stop.
    fn stop(&mut self) -> Result<String>;
    /// Every state the controller reported with a controller timestamp after
    /// `after_ts_s`, oldest first, with when each arrived, waiting up to `wait` for the
    /// first; empty when none came. An error when the stream is lost or a state is not
    /// finite. The default reads the latest state once.
    fn states_after(&mut self, after_ts_s: f64, wait: Duration) -> Result<Vec<(RobotState, Instant)>> {
        let _ = wait;
        let s = self.state()?;
        Ok(if s.timestamp_s > after_ts_s {
            vec![(s, Instant::now())]
        } else {
            vec![]
        })
    }
    /// Whether the controller will run the scripts this client sends (the dashboard's
    /// remote control, safety status, robot mode, no program playing); `Ok` for an arm
    /// without a dashboard.
    fn preflight(&mut self) -> Result<()> {
        Ok(())
    }
}

/// The laser's controller.
pub trait Laser: Send {
    /// Sends one request and returns the checked reply.
    fn request(&mut self, r: &Request) -> Result<Reply>;
    /// The laser daemon's limits, when the last `status` reply came from the daemon;
    /// `None` for a Pi that knows only the SPEC's four actions (degraded mode).
    fn daemon(&self) -> Option<crate::laser_proto::DaemonInfo> {
        None
    }
    /// Writes a keepalive on the held connection without waiting for its reply (daemon
    /// mode). The default sends it as a request and waits.
    fn keepalive_send(&mut self) -> Result<()> {
        self.request(&Request::Keepalive).map(|_| ())
    }
    /// The reply to an owed keepalive, if it has fully arrived; never waits. An error
    /// when its time ran out or it was not a reply.
    fn keepalive_poll(&mut self) -> Result<Option<Reply>> {
        Ok(None)
    }
    /// Whether a keepalive's reply is still owed.
    fn keepalive_owed(&self) -> bool {
        false
    }
    /// Whether this client holds the daemon's key.
    fn has_key(&self) -> bool {
        false
    }
}

/// The OCT scanner.
pub trait OctScanner: Send {
    /// `SetSampleName NAME` (no reply).
    fn set_sample_name(&mut self, name: &str) -> Result<()>;
    /// `StartCapture VolumeScan`, then waits for `CaptureComplete`; `cancel` is polled
    /// while waiting.
    fn capture(&mut self, timeout: Duration, cancel: &AtomicBool) -> Result<()>;
    /// `SaveQueueImages`, then waits for `SaveQueueImagesComplete`; `cancel` is polled.
    fn save(&mut self, timeout: Duration, cancel: &AtomicBool) -> Result<()>;
}

fn resolve(device: &'static str, host: &str, port: u16) -> Result<SocketAddr> {
    let addr = format!("{host}:{port}");
    addr.to_socket_addrs()
        .map_err(|e| HwError::io(device, &addr, e))?
        .next()
        .ok_or_else(|| HwError::io(device, &addr, std::io::Error::other("no address")))
}

// ---------------------------------------------------------------- UR5e

struct Shared {
    latest: Option<(RobotState, Instant)>,
    /// The last [`RECENT`] states and when each arrived, for a watch that must see every
    /// one.
    recent: std::collections::VecDeque<(RobotState, Instant)>,
    error: Option<String>,
}

/// How many recent states the client keeps (0.5 s at 500 Hz).
const RECENT: usize = 256;

fn finite(s: &RobotState) -> Result<()> {
    if s.tcp_pose.iter().chain(&s.q).any(|v| !v.is_finite()) {
        return Err(HwError::Protocol {
            device: UR,
            message: format!(
                "non-finite pose reported: actual_TCP_pose {:?}, actual_q {:?}",
                s.tcp_pose, s.q
            ),
        });
    }
    Ok(())
}

/// UR5e client: an RTDE v2 subscription (a reader thread keeps the latest state) and the
/// URScript port for motion.
pub struct UrClient {
    shared: Arc<(Mutex<Shared>, std::sync::Condvar)>,
    script_addr: SocketAddr,
    script: Option<TcpStream>,
    state_timeout: Duration,
    io_timeout: Duration,
    stop_flag: Arc<std::sync::atomic::AtomicBool>,
    dashboard: Option<crate::dashboard::DashboardClient>,
}

const UR: &str = "robot (RTDE)";

/// The next packet; with a `deadline`, a controller that trickles bytes (each read
/// succeeding, the packet never complete) times out there rather than at each read.
fn read_packet(s: &mut TcpStream, codec: &mut Codec, addr: &str, deadline: Option<Instant>) -> Result<Packet> {
    let mut buf = [0u8; 4096];
    let t0 = Instant::now();
    loop {
        if let Some(p) = codec.next_packet(Side::Controller)? {
            return Ok(p);
        }
        if let Some(d) = deadline {
            let left = d.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(HwError::Timeout {
                    device: UR,
                    what: "a whole RTDE packet during the handshake".into(),
                    after_s: t0.elapsed().as_secs_f64(),
                });
            }
            s.set_read_timeout(Some(left)).map_err(|e| HwError::io(UR, addr, e))?;
        }
        let n = s.read(&mut buf).map_err(|e| HwError::io(UR, addr, e))?;
        if n == 0 {
            return Err(HwError::io(UR, addr, std::io::ErrorKind::UnexpectedEof.into()));
        }
        codec.push(&buf[..n]);
    }
}

impl UrClient {
    /// Connects: protocol version 2, controller version, output recipe, start.
    pub fn connect(
        host: &str,
        rtde_port: u16,
        script_port: u16,
        frequency_hz: f64,
        state_timeout: Duration,
    ) -> Result<Self> {
        let io_timeout = Duration::from_secs(3);
        let addr = resolve(UR, host, rtde_port)?;
        let a = addr.to_string();
        let mut s = TcpStream::connect_timeout(&addr, io_timeout).map_err(|e| HwError::io(UR, &a, e))?;
        s.set_read_timeout(Some(io_timeout))
            .map_err(|e| HwError::io(UR, &a, e))?;
        s.set_nodelay(true).ok();
        let mut codec = Codec::default();
        // The whole handshake must be done within io_timeout.
        let deadline = Some(Instant::now() + io_timeout);
        let send = |s: &mut TcpStream, p: Packet| s.write_all(&p.encode()).map_err(|e| HwError::io(UR, &a, e));
        send(&mut s, Packet::RequestProtocolVersion(PROTOCOL_VERSION))?;
        let proto = |m: String| HwError::Protocol { device: UR, message: m };
        match read_packet(&mut s, &mut codec, &a, deadline)? {
            Packet::ProtocolVersionReply(true) => {}
            other => return Err(proto(format!("controller refused protocol version 2: {other:?}"))),
        }
        send(&mut s, Packet::GetControllerVersion)?;
        match read_packet(&mut s, &mut codec, &a, deadline)? {
            Packet::ControllerVersion(v) if v[0] >= 5 => {}
            other => {
                return Err(proto(format!(
                    "expected a UR e-Series controller (version ≥ 5): {other:?}"
                )))
            }
        }
        send(
            &mut s,
            Packet::SetupOutputs {
                frequency_hz,
                names: OUTPUTS.map(String::from).to_vec(),
            },
        )?;
        let recipe = match read_packet(&mut s, &mut codec, &a, deadline)? {
            Packet::OutputsReply { recipe, types } if recipe != 0 && types == RobotState::types() => {
                Recipe { id: recipe, types }
            }
            other => return Err(proto(format!("output recipe {OUTPUTS:?} not accepted: {other:?}"))),
        };
        send(&mut s, Packet::Start)?;
        s.set_read_timeout(Some(io_timeout))
            .map_err(|e| HwError::io(UR, &a, e))?;
        // Data may already stream after the start reply; the reader thread takes over.
        let shared = Arc::new((
            Mutex::new(Shared {
                latest: None,
                recent: Default::default(),
                error: None,
            }),
            std::sync::Condvar::new(),
        ));
        let stop_flag = Arc::new(std::sync::atomic::AtomicBool::new(false));
        {
            let shared = shared.clone();
            let stop = stop_flag.clone();
            let a = a.clone();
            std::thread::spawn(move || {
                let mut started = false;
                let r: Result<()> = (|| loop {
                    if stop.load(std::sync::atomic::Ordering::Relaxed) {
                        return Ok(());
                    }
                    match read_packet(&mut s, &mut codec, &a, None)? {
                        Packet::StartReply(ok) => {
                            if !ok {
                                return Err(HwError::Protocol {
                                    device: UR,
                                    message: "controller refused to start the RTDE stream".into(),
                                });
                            }
                            started = true;
                        }
                        Packet::Data { recipe: id, payload } if id == recipe.id => {
                            let st = RobotState::from_values(&recipe.unpack(&payload)?)?;
                            let mut g = shared.0.lock().expect("state lock");
                            let now = Instant::now();
                            g.latest = Some((st, now));
                            if g.recent.len() == RECENT {
                                g.recent.pop_front();
                            }
                            g.recent.push_back((st, now));
                            drop(g);
                            shared.1.notify_all();
                        }
                        Packet::Text { message, level, .. } if level <= 1 => {
                            return Err(HwError::Device {
                                device: UR,
                                message: format!("controller error: {message}"),
                            })
                        }
                        _ => {}
                    }
                    let _ = started;
                })();
                if let Err(e) = r {
                    shared.0.lock().expect("state lock").error = Some(e.to_string());
                    shared.1.notify_all();
                }
            });
        }
        let client = UrClient {
            shared,
            script_addr: resolve("robot (URScript)", host, script_port)?,
            script: None,
            state_timeout,
            io_timeout,
            stop_flag,
            dashboard: None,
        };
        // Wait for the first state.
        let t0 = Instant::now();
        loop {
            {
                let g = client.shared.0.lock().expect("state lock");
                if let Some(e) = &g.error {
                    return Err(HwError::Device {
                        device: UR,
                        message: e.clone(),
                    });
                }
                if g.latest.is_some() {
                    break;
                }
            }
            if t0.elapsed() > io_timeout {
                return Err(HwError::Timeout {
                    device: UR,
                    what: "the first RTDE data package".into(),
                    after_s: io_timeout.as_secs_f64(),
                });
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(client)
    }

    /// Also connects to the dashboard server at `host:port`, which [`Arm::preflight`]
    /// then asks whether the controller will run scripts.
    pub fn with_dashboard(mut self, host: &str, port: u16) -> Result<Self> {
        let addr = resolve("robot (dashboard)", host, port)?;
        self.dashboard = Some(crate::dashboard::DashboardClient::connect(addr, self.io_timeout)?);
        Ok(self)
    }

    fn send_script(&mut self, s: &Script) -> Result<String> {
        let line = s.encode()?;
        let a = self.script_addr.to_string();
        for attempt in 0..2 {
            if self.script.is_none() {
                let st = TcpStream::connect_timeout(&self.script_addr, self.io_timeout)
                    .map_err(|e| HwError::io("robot (URScript)", &a, e))?;
                st.set_write_timeout(Some(self.io_timeout)).ok();
                // The secondary interface streams robot state at us: drain and discard it.
                if let Ok(mut r) = st.try_clone() {
                    std::thread::spawn(move || {
                        let mut b = [0u8; 4096];
                        while matches!(r.read(&mut b), Ok(n) if n > 0) {}
                    });
                }
                self.script = Some(st);
            }
            match self.script.as_mut().expect("just connected").write_all(line.as_bytes()) {
                Ok(()) => return Ok(line),
                Err(e) if attempt == 1 => return Err(HwError::io("robot (URScript)", &a, e)),
                Err(_) => self.script = None,
            }
        }
        unreachable!("two attempts return")
    }
}

impl Drop for UrClient {
    fn drop(&mut self) {
        self.stop_flag.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

impl Arm for UrClient {
    fn preflight(&mut self) -> Result<()> {
        let Some(d) = self.dashboard.as_mut() else {
            return Ok(());
        };
        d.status()?.ready().map_err(|message| HwError::Device {
            device: "robot (dashboard)",
            message,
        })
    }

    fn state(&mut self) -> Result<RobotState> {
        let g = self.shared.0.lock().expect("state lock");
        if let Some(e) = &g.error {
            return Err(HwError::Device {
                device: UR,
                message: format!("RTDE stream lost: {e}"),
            });
        }
        let (s, at) = g.latest.ok_or_else(|| HwError::Device {
            device: UR,
            message: "no robot state yet".into(),
        })?;
        if at.elapsed() > self.state_timeout {
            return Err(HwError::Timeout {
                device: UR,
                what: "a fresh RTDE data package".into(),
                after_s: at.elapsed().as_secs_f64(),
            });
        }
        finite(&s)?;
        Ok(s)
    }

    fn states_after(&mut self, after_ts_s: f64, wait: Duration) -> Result<Vec<(RobotState, Instant)>> {
        let (lock, cv) = &*self.shared;
        let deadline = Instant::now() + wait;
        let mut g = lock.lock().expect("state lock");
        loop {
            if let Some(e) = &g.error {
                return Err(HwError::Device {
                    device: UR,
                    message: format!("RTDE stream lost: {e}"),
                });
            }
            let new: Vec<(RobotState, Instant)> = g
                .recent
                .iter()
                .filter(|s| s.0.timestamp_s > after_ts_s)
                .copied()
                .collect();
            let left = deadline.saturating_duration_since(Instant::now());
            if !new.is_empty() || left.is_zero() {
                drop(g);
                new.iter().try_for_each(|s| finite(&s.0))?;
                return Ok(new);
            }
            g = cv.wait_timeout(g, left).expect("state lock").0;
        }
    }

    fn move_linear(&mut self, pose: [f64; 6], speed_m_s: f64, accel_m_s2: f64) -> Result<String> {
        self.send_script(&Script::Movel {
            pose,
            a: accel_m_s2,
            v: speed_m_s,
        })
    }

    fn stop(&mut self) -> Result<String> {
        self.send_script(&Script::Stopl(2.0))
    }
}

// ---------------------------------------------------------------- laser Pi

/// The laser Pi client.
///
/// Two modes, told apart by the Pi's `status` reply ([`Reply::daemon_info`]):
/// - **daemon** (this project's `rats-laserd`): one connection held for the session; the
///   executor sends keepalives on it through every exposure, so the daemon's deadman ends
///   the emission if this process dies, hangs or loses the network. With a key
///   ([`PiLaser::with_key`]) `start`, `set_pwm` and `ack` carry the daemon's proof over
///   the connection's nonce ([`crate::laserd::auth`]).
/// - **degraded** (a Pi that knows only the four SPEC actions): one connection per
///   request, as the reference client does; only this process's watchdog guards the
///   exposure.
///
/// Requests on the held connection are pipelined: a keepalive is written without waiting
/// for its reply ([`Laser::keepalive_send`], read later by [`Laser::keepalive_poll`]), and
/// a request sent behind it goes out at once, its reply read after the keepalive's. Every
/// reply is awaited within `timeout` as a whole (a Pi that trickles bytes times out as one
/// that is silent does). After any error on the held connection it is dropped (a late
/// reply must never answer the next request); dropping it while the laser is on is itself
/// a stop for the daemon.
pub struct PiLaser {
    addr: SocketAddr,
    timeout: Duration,
    conn: Option<Held>,
    daemon: Option<crate::laser_proto::DaemonInfo>,
    key: Option<crate::laserd::auth::Key>,
}

const PI: &str = "laser (Pi)";

/// A connection to the Pi with the replies it still owes, in order.
struct Held {
    s: TcpStream,
    a: String,
    buf: Vec<u8>,
    nonce: Option<String>,
    owed: std::collections::VecDeque<(Request, Instant)>,
}

impl Held {
    fn connect(addr: SocketAddr, timeout: Duration) -> Result<Held> {
        let a = addr.to_string();
        let s = TcpStream::connect_timeout(&addr, timeout).map_err(|e| HwError::io(PI, &a, e))?;
        s.set_write_timeout(Some(timeout)).map_err(|e| HwError::io(PI, &a, e))?;
        s.set_nodelay(true).ok();
        Ok(Held {
            s,
            a,
            buf: Vec::new(),
            nonce: None,
            owed: Default::default(),
        })
    }

    fn send(&mut self, r: &Request, bytes: &[u8]) -> Result<()> {
        self.s.write_all(bytes).map_err(|e| HwError::io(PI, &self.a, e))?;
        self.owed.push_back((r.clone(), Instant::now()));
        Ok(())
    }

    /// One whole JSON value from the front of the buffer, if one is there; an error
    /// when the bytes can never become one.
    fn take_value(&mut self, r: &Request, t0: Instant) -> Result<Option<Vec<u8>>> {
        let start = self
            .buf
            .iter()
            .position(|b| !b.is_ascii_whitespace())
            .unwrap_or(self.buf.len());
        self.buf.drain(..start);
        if self.buf.is_empty() {
            return Ok(None);
        }
        let mut it = serde_json::Deserializer::from_slice(&self.buf).into_iter::<serde_json::Value>();
        match it.next() {
            Some(Ok(_)) => {
                let n = it.byte_offset();
                Ok(Some(self.buf.drain(..n).collect()))
            }
            Some(Err(e)) if e.is_eof() && self.buf.len() < MAX_REPLY => Ok(None),
            Some(Err(e)) if e.is_eof() => Err(incomplete_or_timeout(r, &self.buf, t0)),
            // Not JSON at all: the reply decoder names it.
            _ => Ok(Some(std::mem::take(&mut self.buf))),
        }
    }

    /// The next owed reply, waiting until `timeout` after its request was sent; with
    /// `wait` false, `None` at once when it has not fully arrived.
    fn reply(&mut self, timeout: Duration, wait: bool) -> Result<Option<(Request, Reply)>> {
        let (r, sent) = self.owed.front().cloned().ok_or_else(|| HwError::Protocol {
            device: PI,
            message: "no reply is owed".into(),
        })?;
        let mut chunk = [0u8; MAX_REPLY];
        loop {
            if let Some(bytes) = self.take_value(&r, sent)? {
                self.owed.pop_front();
                let rep = Reply::decode(&bytes, &r)?;
                if let Some(n) = &rep.nonce {
                    self.nonce = Some(n.clone());
                }
                return Ok(Some((r, rep)));
            }
            let left = timeout.saturating_sub(sent.elapsed());
            if left.is_zero() {
                return Err(incomplete_or_timeout(&r, &self.buf, sent));
            }
            let io = |e| HwError::io(PI, &self.a, e);
            if wait {
                self.s.set_read_timeout(Some(left)).map_err(io)?;
            } else {
                self.s.set_nonblocking(true).map_err(io)?;
            }
            let got = self.s.read(&mut chunk);
            if !wait {
                self.s.set_nonblocking(false).map_err(|e| HwError::io(PI, &self.a, e))?;
            }
            match got {
                Ok(0) if self.buf.is_empty() => {
                    return Err(HwError::Protocol {
                        device: PI,
                        message: format!("connection closed with no reply to `{}`", r.action()),
                    })
                }
                Ok(0) => return Err(incomplete_or_timeout(&r, &self.buf, sent)),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    if !wait {
                        return Ok(None);
                    }
                    return Err(incomplete_or_timeout(&r, &self.buf, sent));
                }
                Err(e) => return Err(HwError::io(PI, &self.a, e)),
            }
        }
    }
}

impl PiLaser {
    /// A client for the Pi at `host:port` with a per-request timeout.
    pub fn new(host: &str, port: u16, timeout: Duration) -> Result<Self> {
        Ok(PiLaser {
            addr: resolve(PI, host, port)?,
            timeout,
            conn: None,
            daemon: None,
            key: None,
        })
    }

    /// Proves `start`, `set_pwm` and `ack` with `key` (rig.toml `laser.key`).
    pub fn with_key(mut self, key: Option<crate::laserd::auth::Key>) -> Self {
        self.key = key;
        self
    }

    /// A function that stops the laser on fresh connections and confirms with `status`
    /// that it is off (error paths and the watchdog; independent of this client's
    /// connection).
    pub fn stopper(&self) -> impl Fn() -> Result<()> + Send + Sync + 'static {
        let (addr, timeout) = (self.addr, self.timeout);
        move || {
            one_shot(addr, timeout, &Request::Stop)?;
            let st = one_shot(addr, timeout, &Request::Status)?;
            if st.emitting() {
                return Err(HwError::Device {
                    device: PI,
                    message: format!("still emitting after `stop`: {st:?}"),
                });
            }
            Ok(())
        }
    }

    /// Sends `r` on the held connection (pipelined behind any owed keepalive) and reads
    /// the replies up to its own.
    fn on_held(&mut self, r: &Request) -> Result<Reply> {
        if self.conn.is_none() {
            self.conn = Some(Held::connect(self.addr, self.timeout)?);
        }
        let authed = self.key.is_some() && r.needs_auth();
        if authed && self.conn.as_ref().is_some_and(|c| c.nonce.is_none()) {
            self.on_held(&Request::Status)?;
        }
        let bytes = match (&self.key, authed) {
            (Some(key), true) => {
                let c = self.conn.as_ref().expect("connected above");
                let nonce = c.nonce.as_deref().ok_or_else(|| HwError::Protocol {
                    device: PI,
                    message: "the laser daemon's status reply carried no nonce: cannot authenticate".into(),
                })?;
                r.encode_authenticated(key, nonce)?
            }
            _ => r.encode()?,
        };
        let c = self.conn.as_mut().expect("connected above");
        c.send(r, &bytes)?;
        loop {
            let (req, rep) = c.reply(self.timeout, true)?.expect("a waited reply");
            if c.owed.is_empty() {
                return Ok(rep);
            }
            let _ = req; // an owed keepalive's reply: its news is in the reply to `r`
        }
    }
}

fn one_shot(addr: SocketAddr, timeout: Duration, r: &Request) -> Result<Reply> {
    let bytes = r.encode()?;
    let mut c = Held::connect(addr, timeout)?;
    c.send(r, &bytes)?;
    Ok(c.reply(timeout, true)?.expect("a waited reply").1)
}

impl Laser for PiLaser {
    fn request(&mut self, r: &Request) -> Result<Reply> {
        let reply = if self.daemon.is_none() {
            one_shot(self.addr, self.timeout, r)
        } else {
            // Start, stop and status may go again on a fresh connection when the held
            // one was closed while idle; set_pwm and keepalive never (a keepalive on
            // another connection would not be the owner's).
            let retry = matches!(r, Request::Start { .. } | Request::Stop | Request::Status);
            let mut out = None;
            for attempt in 0..2 {
                match self.on_held(r) {
                    Ok(rep) => {
                        out = Some(Ok(rep));
                        break;
                    }
                    Err(e) => {
                        self.conn = None;
                        let transport = matches!(e, HwError::Transport { .. })
                            || matches!(&e, HwError::Protocol { message, .. } if message.contains("connection closed"));
                        out = Some(Err(e));
                        if !(retry && transport && attempt == 0) {
                            break;
                        }
                    }
                }
            }
            out.expect("one attempt at least")
        };
        if let (Ok(rep), Request::Status) = (&reply, r) {
            let info = rep.daemon_info();
            if info.is_none() {
                self.conn = None;
            }
            self.daemon = info;
        }
        reply
    }

    fn keepalive_send(&mut self) -> Result<()> {
        let bytes = Request::Keepalive.encode()?;
        let c = self.conn.as_mut().ok_or_else(|| HwError::Device {
            device: PI,
            message: "keepalive with no connection held to the laser daemon".into(),
        })?;
        let r = c.send(&Request::Keepalive, &bytes);
        if r.is_err() {
            self.conn = None;
        }
        r
    }

    fn keepalive_poll(&mut self) -> Result<Option<Reply>> {
        let Some(c) = self.conn.as_mut() else { return Ok(None) };
        if c.owed.is_empty() {
            return Ok(None);
        }
        match c.reply(self.timeout, false) {
            Ok(got) => Ok(got.map(|(_, rep)| rep)),
            Err(e) => {
                self.conn = None;
                Err(e)
            }
        }
    }

    fn keepalive_owed(&self) -> bool {
        self.conn.as_ref().is_some_and(|c| !c.owed.is_empty())
    }

    fn daemon(&self) -> Option<crate::laser_proto::DaemonInfo> {
        self.daemon.clone()
    }

    fn has_key(&self) -> bool {
        self.key.is_some()
    }
}

/// The error for a reply not complete when the timeout ran out: a protocol error when
/// some bytes came (a malformed or trickling reply), a timeout when none did.
fn incomplete_or_timeout(r: &Request, buf: &[u8], t0: Instant) -> HwError {
    if buf.is_empty() {
        HwError::Timeout {
            device: PI,
            what: format!("the reply to `{}` (got \"\")", r.action()),
            after_s: t0.elapsed().as_secs_f64(),
        }
    } else {
        HwError::Protocol {
            device: PI,
            message: format!(
                "reply to `{}` is not a valid reply object (incomplete after {:.3} s): {:?}",
                r.action(),
                t0.elapsed().as_secs_f64(),
                String::from_utf8_lossy(buf)
            ),
        }
    }
}

// ---------------------------------------------------------------- Lumedica OCT

/// The Lumedica client over any serial port (a real one, or a pty in simulation).
pub struct LumedicaClient {
    port: Box<dyn serialport::SerialPort>,
    lines: LineBuffer,
}

const OCT: &str = "OCT (Lumedica)";

impl LumedicaClient {
    /// Opens a serial device at 115200 8N1 (or the configured baud).
    pub fn open(path: &str, baud: u32) -> Result<Self> {
        let port = serialport::new(path, baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .timeout(Duration::from_millis(50))
            .open()
            .map_err(|e| HwError::io(OCT, path, std::io::Error::other(e.description)))?;
        Ok(Self::from_port(port))
    }

    /// Wraps an open port.
    pub fn from_port(mut port: Box<dyn serialport::SerialPort>) -> Self {
        port.set_timeout(Duration::from_millis(50)).ok();
        LumedicaClient {
            port,
            lines: LineBuffer::default(),
        }
    }

    /// Sends `c`. Whatever the scanner sent before is discarded first (the port's input
    /// buffer and any partial line): a late `CaptureComplete` of an earlier capture must
    /// never answer this command's wait.
    fn send(&mut self, c: &Command) -> Result<()> {
        let b = c.encode()?;
        self.port.clear(serialport::ClearBuffer::Input).map_err(|e| {
            HwError::io(
                OCT,
                self.port.name().unwrap_or_default(),
                std::io::Error::other(e.description),
            )
        })?;
        self.lines = LineBuffer::default();
        self.port
            .write_all(&b)
            .and_then(|_| self.port.flush())
            .map_err(|e| HwError::io(OCT, self.port.name().unwrap_or_default(), e))
    }

    fn wait_for(&mut self, want: Event, timeout: Duration, cancel: &AtomicBool) -> Result<()> {
        let t0 = Instant::now();
        let mut b = [0u8; 256];
        loop {
            if cancel.load(std::sync::atomic::Ordering::SeqCst) {
                return Err(HwError::Interrupted(format!(
                    "cancelled while the OCT ran (waiting for {want:?})"
                )));
            }
            while let Some(line) = self.lines.next_line()? {
                if line.trim().is_empty() {
                    continue;
                }
                if Event::decode(&line)? == want {
                    return Ok(());
                }
            }
            if t0.elapsed() > timeout {
                return Err(HwError::Timeout {
                    device: OCT,
                    what: format!("{want:?}"),
                    after_s: t0.elapsed().as_secs_f64(),
                });
            }
            match self.port.read(&mut b) {
                Ok(n) => self.lines.push(&b[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut || e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => return Err(HwError::io(OCT, self.port.name().unwrap_or_default(), e)),
            }
        }
    }
}

impl OctScanner for LumedicaClient {
    fn set_sample_name(&mut self, name: &str) -> Result<()> {
        self.send(&Command::SetSampleName(name.into()))
    }
    fn capture(&mut self, timeout: Duration, cancel: &AtomicBool) -> Result<()> {
        self.send(&Command::StartCaptureVolume)?;
        self.wait_for(Event::CaptureComplete, timeout, cancel)
    }
    fn save(&mut self, timeout: Duration, cancel: &AtomicBool) -> Result<()> {
        self.send(&Command::SaveQueueImages)?;
        self.wait_for(Event::SaveComplete, timeout, cancel)
    }
}
