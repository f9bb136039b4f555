//! Device traits and the clients that speak to real (or simulated) devices over real
//! transports: TCP for the UR controller and the laser's Pi, a serial line for the OCT.

use crate::error::{HwError, Result};
use crate::laser_proto::{Reply, Request};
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

mod pi;
pub use pi::PiLaser;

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
