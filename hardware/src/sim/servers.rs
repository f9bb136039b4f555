//! The simulated devices' servers over the shared [`SimState`]: the UR controller's
//! RTDE and script ports, the laser's Pi, the Lumedica on a pty. Each survives hostile
//! clients (random bytes, cut-off packets, trickling writes, too many connections).

use super::{rtde_vars, SimState};
use crate::laser_proto::Request;
use crate::lumedica_proto::{Command, Event, LineBuffer};
use crate::rig_config::RigConfig;
use crate::rtde::{self, Codec, Packet, Side};
use crate::urscript::Script;
use rats_engine::see::oct::Volume;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Most sessions one simulated device serves at once; a client beyond them is closed at
/// once (a hostile client opening connections in a loop cannot exhaust threads).
pub const MAX_SESSIONS_PER_DEVICE: usize = 16;

/// How long the laser daemon waits for a request's last byte after its first: 0.5 s (the
/// client writes a request in one call; a client that trickles is dropped).
pub const PI_REQUEST_DEADLINE: Duration = Duration::from_millis(500);

/// Loopback ports of the simulated devices; 0 picks a free one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SimPorts {
    /// RTDE (a controller: 30004).
    pub rtde: u16,
    /// URScript (30002).
    pub script: u16,
    /// Dashboard (29999).
    pub dashboard: u16,
    /// The laser daemon (8000).
    pub laser: u16,
}

impl SimPorts {
    /// The ports of the lab: RTDE 30004, script 30002, dashboard 29999, laser 8000.
    pub const LAB: SimPorts = SimPorts {
        rtde: 30004,
        script: 30002,
        dashboard: 29999,
        laser: 8000,
    };
}

/// The simulated laser's PWM output: the laser daemon ([`crate::laserd`], the code that
/// runs on the Pi) drives it, and it drives the simulated world's laser.
pub struct SimOutput(pub Arc<Mutex<SimState>>);

impl crate::laserd::PwmOutput for SimOutput {
    fn set(&mut self, duty_pct: f64, frequency_hz: f64) -> std::io::Result<()> {
        lock(&self.0).pwm(duty_pct, frequency_hz);
        Ok(())
    }
    fn off(&mut self) -> std::io::Result<()> {
        let mut g = lock(&self.0);
        let f = g.freq;
        g.pwm(0.0, f);
        Ok(())
    }
    fn describe(&self) -> String {
        "simulated laser (the simulated rig's world)".into()
    }
}

/// The request hook of the simulated rig's daemon: records each request in the world
/// and injects the laser faults of [`super::Faults`].
fn laser_hook(w: Arc<Mutex<SimState>>) -> crate::laserd::RequestHook {
    use crate::laserd::Delivery;
    Arc::new(move |req: &Request| {
        let mut g = lock(&w);
        let action = req.action().to_string();
        g.laser_requests.push(action.clone());
        let nth = g.laser_requests.iter().filter(|a| **a == action).count();
        let hit = |f: &mut Option<(String, usize)>| match f {
            Some((a, n)) if *a == action && *n == nth => {
                *f = None;
                true
            }
            _ => false,
        };
        if hit(&mut g.faults.laser_silent) {
            return Delivery::Silent;
        }
        if hit(&mut g.faults.laser_garbage) {
            return Delivery::Garbage;
        }
        if hit(&mut g.faults.laser_trickle) {
            return Delivery::Trickle;
        }
        if action == "stop" && g.faults.laser_stop_silent > 0 {
            g.faults.laser_stop_silent -= 1;
            return Delivery::Silent;
        }
        Delivery::Send
    })
}

fn lock(w: &Arc<Mutex<SimState>>) -> MutexGuard<'_, SimState> {
    w.lock().unwrap_or_else(|p| p.into_inner())
}

/// Addresses and ports of a running simulated rig.
pub struct SimRig {
    /// The shared truth.
    pub state: Arc<Mutex<SimState>>,
    /// RTDE address.
    pub rtde: SocketAddr,
    /// Script address.
    pub script: SocketAddr,
    /// Dashboard server address.
    pub dashboard: SocketAddr,
    /// Laser Pi address (the laser daemon).
    pub pi: SocketAddr,
    /// The laser daemon serving `pi`: the same code as on the Pi, with [`SimOutput`].
    pub laserd: crate::laserd::Daemon,
    /// The host side of the OCT pty, until a client takes it.
    oct_port: Option<serialport::TTYPort>,
    /// Where the simulated scanner saves B-scans.
    pub save_dir: PathBuf,
    shutdown: Arc<AtomicBool>,
    /// Panics and refused connections of the device threads.
    pub stats: Arc<SessionStats>,
}

/// Counters of the simulated devices' session threads, for tests of hostile clients.
#[derive(Debug, Default)]
pub struct SessionStats {
    /// Session threads that ended in a panic (a simulated device must never panic).
    pub panics: AtomicUsize,
    /// Connections closed at once because [`MAX_SESSIONS_PER_DEVICE`] were open.
    pub refused: AtomicUsize,
}

/// Runs `f`, counting a panic in `stats` instead of letting it end the thread silently.
fn counted(stats: &SessionStats, f: impl FnOnce()) {
    if std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).is_err() {
        stats.panics.fetch_add(1, Ordering::SeqCst);
    }
}

fn spawn_listener(
    port: u16,
    shutdown: Arc<AtomicBool>,
    stats: Arc<SessionStats>,
    handler: impl Fn(TcpStream) + Send + Sync + 'static,
) -> std::io::Result<SocketAddr> {
    let l = TcpListener::bind(("127.0.0.1", port))?;
    l.set_nonblocking(true)?;
    let addr = l.local_addr()?;
    let handler = Arc::new(handler);
    let open = Arc::new(AtomicUsize::new(0));
    std::thread::spawn(move || {
        while !shutdown.load(Ordering::Relaxed) {
            match l.accept() {
                Ok((s, _)) => {
                    if open.load(Ordering::SeqCst) >= MAX_SESSIONS_PER_DEVICE {
                        stats.refused.fetch_add(1, Ordering::SeqCst);
                        s.shutdown(Shutdown::Both).ok();
                        continue;
                    }
                    s.set_nonblocking(false).ok();
                    let (h, open, stats) = (handler.clone(), open.clone(), stats.clone());
                    open.fetch_add(1, Ordering::SeqCst);
                    std::thread::spawn(move || {
                        counted(&stats, || h(s));
                        open.fetch_sub(1, Ordering::SeqCst);
                    });
                }
                Err(_) => std::thread::sleep(Duration::from_millis(2)),
            }
        }
    });
    Ok(addr)
}

impl SimRig {
    /// Starts the simulated devices over `world`. `oct` gives the scanner's volume size
    /// and spacing; B-scans go under `save_dir`.
    pub fn start(state: SimState, rig: &RigConfig, save_dir: PathBuf) -> std::io::Result<Self> {
        Self::start_with(
            state,
            rig,
            save_dir,
            &crate::laserd::Config::default(),
            SimPorts::default(),
        )
    }

    /// [`SimRig::start`] with the laser daemon's limits, on the loopback ports `ports`.
    pub fn start_with(
        state: SimState,
        rig: &RigConfig,
        save_dir: PathBuf,
        laserd_config: &crate::laserd::Config,
        ports: SimPorts,
    ) -> std::io::Result<Self> {
        let world = Arc::new(Mutex::new(state));
        let shutdown = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(SessionStats::default());
        let rtde = {
            let (w, sd) = (world.clone(), shutdown.clone());
            spawn_listener(ports.rtde, shutdown.clone(), stats.clone(), move |s| {
                rtde_session(s, &w, &sd)
            })?
        };
        let script = {
            let (w, sd) = (world.clone(), shutdown.clone());
            spawn_listener(ports.script, shutdown.clone(), stats.clone(), move |s| {
                script_session(s, &w, &sd)
            })?
        };
        let dashboard = {
            let (w, sd) = (world.clone(), shutdown.clone());
            spawn_listener(ports.dashboard, shutdown.clone(), stats.clone(), move |s| {
                dashboard_session(s, &w, &sd)
            })?
        };
        let laserd = crate::laserd::Daemon::start(
            TcpListener::bind(("127.0.0.1", ports.laser))?,
            laserd_config.clone(),
            Box::new(SimOutput(world.clone())),
            crate::laserd::Hooks {
                events: {
                    let w = world.clone();
                    Arc::new(move |e: &crate::laserd::Event| {
                        let mut g = lock(&w);
                        if g.laser_events.len() == super::LASER_EVENTS_KEPT {
                            g.laser_events.pop_front();
                        }
                        g.laser_events.push_back(e.clone());
                    })
                },
                request: Some(laser_hook(world.clone())),
                tick: None,
            },
        )?;
        let pi = laserd.addr();
        let mut sim = SimRig {
            state: world,
            rtde,
            script,
            dashboard,
            pi,
            laserd,
            oct_port: None,
            save_dir,
            shutdown,
            stats,
        };
        sim.oct_port = Some(sim.new_oct_port(rig)?);
        Ok(sim)
    }

    /// The shared truth, locked.
    pub fn state(&self) -> MutexGuard<'_, SimState> {
        lock(&self.state)
    }

    /// The client side of the OCT serial line (once).
    pub fn take_oct_port(&mut self) -> Option<serialport::TTYPort> {
        self.oct_port.take()
    }

    /// A new pty pair for a second OCT client session (the device thread keeps serving
    /// the first pty; a fresh device thread serves this one).
    pub fn new_oct_port(&mut self, rig: &RigConfig) -> std::io::Result<serialport::TTYPort> {
        let (master, slave) = serialport::TTYPort::pair().map_err(|e| std::io::Error::other(e.to_string()))?;
        let (w, sd, stats) = (self.state.clone(), self.shutdown.clone(), self.stats.clone());
        let (o, dir) = (rig.oct.clone(), self.save_dir.clone());
        let sp = rig.calibration.oct_spacing;
        std::thread::spawn(move || {
            counted(&stats, || {
                lumedica_device(master, &w, &sd, [o.a_scans, o.b_scans, o.depth_px], sp, dir)
            })
        });
        Ok(slave)
    }
}

impl Drop for SimRig {
    fn drop(&mut self) {
        self.shutdown.store(true, Ordering::Relaxed);
    }
}

fn rtde_session(mut s: TcpStream, w: &Arc<Mutex<SimState>>, shutdown: &AtomicBool) {
    s.set_read_timeout(Some(Duration::from_millis(2))).ok();
    s.set_nodelay(true).ok();
    let mut codec = Codec::default();
    let mut buf = [0u8; 1024];
    let mut streaming = false;
    let mut period = Duration::from_millis(8);
    let mut recipe_id = 0u8;
    let mut recipe: Vec<String> = Vec::new();
    let mut next = Instant::now();
    // Reads never block: the stream keeps its period on the clock (`thread::sleep` is
    // precise; a socket read timeout is rounded up to the kernel's tick, 4–10 ms).
    // Writes block as a controller's do.
    while !shutdown.load(Ordering::Relaxed) {
        let now = Instant::now();
        let wake = if streaming {
            next.min(now + Duration::from_millis(1))
        } else {
            now + Duration::from_millis(1)
        };
        std::thread::sleep(wake.saturating_duration_since(now));
        if s.set_nonblocking(true).is_err() {
            return;
        }
        let got = s.read(&mut buf);
        if s.set_nonblocking(false).is_err() {
            return;
        }
        match got {
            Ok(0) => return,
            Ok(n) => codec.push(&buf[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => return,
        }
        loop {
            let p = match codec.next_packet(Side::Client) {
                Ok(Some(p)) => p,
                Ok(None) => break,
                Err(_) => return,
            };
            let reply = match p {
                Packet::RequestProtocolVersion(v) => Packet::ProtocolVersionReply(v == 2),
                Packet::GetControllerVersion => Packet::ControllerVersion([5, 11, 0, 0]),
                Packet::SetupOutputs { frequency_hz, names } => {
                    // Each name's type, or NOT_FOUND, as a controller answers.
                    let types: Vec<String> = names
                        .iter()
                        .map(|n| rtde_vars::output_type(n).unwrap_or("NOT_FOUND").to_string())
                        .collect();
                    let ok = !names.is_empty()
                        && types.iter().all(|t| t != "NOT_FOUND")
                        && frequency_hz > 0.0
                        && frequency_hz <= 500.0;
                    if ok {
                        recipe_id = 1;
                        recipe = names.clone();
                        // A client may ask for any positive rate; the period is capped at
                        // a minute (1/f of a tiny f does not fit a Duration).
                        period = Duration::try_from_secs_f64(1.0 / frequency_hz)
                            .unwrap_or(Duration::MAX)
                            .min(Duration::from_secs(60));
                    }
                    Packet::OutputsReply {
                        recipe: if ok { 1 } else { 0 },
                        types,
                    }
                }
                Packet::SetupInputs(names) => Packet::InputsReply {
                    recipe: 0,
                    types: names.iter().map(|_| "NOT_FOUND".to_string()).collect(),
                },
                Packet::Start => {
                    streaming = recipe_id != 0;
                    Packet::StartReply(streaming)
                }
                Packet::Pause => {
                    streaming = false;
                    Packet::PauseReply(true)
                }
                _ => continue,
            };
            if s.write_all(&reply.encode()).is_err() {
                return;
            }
        }
        if streaming && Instant::now() >= next {
            // On the period's grid; after a stall (a descheduled thread) from now on.
            next = (next + period).max(Instant::now());
            let garbage = {
                let mut g = lock(w);
                match g.faults.rtde_garbage_at_move {
                    Some(n) if g.moves >= n => {
                        g.faults.rtde_garbage_at_move = None;
                        true
                    }
                    _ => false,
                }
            };
            if garbage {
                // A controller gone wrong: bytes that do not frame as RTDE packets.
                let junk: Vec<u8> = (0..64u32).map(|i| (i.wrapping_mul(167) ^ 0x5a) as u8).collect();
                let _ = s.write_all(&[0, 2, b'U']);
                let _ = s.write_all(&junk);
                continue;
            }
            let (states, drop_now) = {
                let mut g = lock(w);
                if g.rtde_stalled() {
                    continue;
                }
                let mut st = g.robot_state();
                let mut states = vec![st];
                if g.glitch(&mut st) {
                    // The bad sample, then at once a good one (two samples in one read,
                    // as a loaded network delivers them): only a watch of every sample
                    // sees the bad one.
                    let mut good = states[0];
                    good.timestamp_s += 1e-4;
                    states = vec![st, good];
                }
                states.iter().for_each(|st| g.sample_sent(st));
                let drop_now = match g.faults.rtde_disconnect_at_move {
                    // The first sample after the N-th move command: the arm is moving
                    // or settling.
                    Some(n) if g.moves >= n => {
                        g.faults.rtde_disconnect_at_move = None;
                        true
                    }
                    _ => false,
                };
                (states, drop_now)
            };
            if drop_now {
                s.shutdown(Shutdown::Both).ok();
                return;
            }
            let mut bytes = Vec::new();
            for state in &states {
                let pkt = Packet::Data {
                    recipe: recipe_id,
                    payload: {
                        let mut p = Vec::new();
                        recipe.iter().for_each(|n| rtde_vars::pack_output(&mut p, n, state));
                        p
                    },
                };
                bytes.extend(pkt.encode());
            }
            if s.write_all(&bytes).is_err() {
                return;
            }
        }
    }
}

fn script_session(mut s: TcpStream, w: &Arc<Mutex<SimState>>, shutdown: &AtomicBool) {
    s.set_read_timeout(Some(Duration::from_millis(20))).ok();
    serve_lines(&mut s, shutdown, OnIdle::Close, |_, l| {
        if let Ok(cmd) = Script::decode(&l) {
            lock(w).script(cmd);
        }
        ControlFlow::Continue(())
    });
}

/// What a session does when its stream reads nothing or fails.
#[derive(Clone, Copy, PartialEq, Eq)]
enum OnIdle {
    /// A TCP peer: end of stream or an error ends the session.
    Close,
    /// A pty with no peer yet, or between peers: wait and read again.
    Wait,
}

/// The line loop every text session shares: read what arrives (a read timeout lets it
/// notice `shutdown`), split it into lines ([`LineBuffer`], which drops over-long ones)
/// and hand each to `line` with the stream, for replies; `line` breaks to end the session.
fn serve_lines<S: Read>(
    s: &mut S,
    shutdown: &AtomicBool,
    idle: OnIdle,
    mut line: impl FnMut(&mut S, String) -> ControlFlow<()>,
) {
    let mut lines = LineBuffer::default();
    let mut buf = [0u8; 1024];
    while !shutdown.load(Ordering::Relaxed) {
        match s.read(&mut buf) {
            Ok(0) if idle == OnIdle::Close => return,
            Ok(0) => std::thread::sleep(Duration::from_millis(5)),
            Ok(n) => lines.push(&buf[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) if idle == OnIdle::Close => return,
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
        while let Ok(Some(l)) = lines.next_line() {
            if line(s, l).is_break() {
                return;
            }
        }
    }
}

/// The dashboard server (SPEC §10, port 29999) as an e-Series answers: a greeting, then
/// one reply line per request line.
fn dashboard_session(mut s: TcpStream, w: &Arc<Mutex<SimState>>, shutdown: &AtomicBool) {
    s.set_read_timeout(Some(Duration::from_millis(20))).ok();
    if s.write_all(format!("{}\n", crate::dashboard::GREETING).as_bytes())
        .is_err()
    {
        return;
    }
    serve_lines(&mut s, shutdown, OnIdle::Close, |s, l| {
        let reply = {
            let mut g = lock(w);
            g.update();
            let safety = match g.safety_status {
                rtde::SAFETY_NORMAL => "NORMAL",
                rtde::SAFETY_PROTECTIVE_STOP => "PROTECTIVE_STOP",
                _ => "FAULT",
            };
            let moving = g.arm_moving();
            match l.trim() {
                "is in remote control" => g.remote_control.to_string(),
                "robotmode" => "Robotmode: RUNNING".into(),
                "safetystatus" => format!("Safetystatus: {safety}"),
                "safetymode" => format!("Safetymode: {safety}"),
                "programState" => if moving {
                    "PLAYING <unnamed>"
                } else {
                    "STOPPED <unnamed>"
                }
                .into(),
                "running" => format!("Program running: {moving}"),
                "PolyscopeVersion" => "URSoftware 5.11.0.108249 (Mar 15 2022)".into(),
                "get robot model" => "UR5".into(),
                "stop" => "Stopped".into(),
                "quit" => {
                    let _ = s.write_all(b"Disconnected\n");
                    return ControlFlow::Break(());
                }
                other => format!("could not understand: '{other}'"),
            }
        };
        match s.write_all(format!("{reply}\n").as_bytes()) {
            Ok(()) => ControlFlow::Continue(()),
            Err(_) => ControlFlow::Break(()),
        }
    });
}

fn lumedica_device(
    mut port: serialport::TTYPort,
    w: &Arc<Mutex<SimState>>,
    shutdown: &AtomicBool,
    size: [usize; 3],
    spacing: rats_engine::see::geometry::OctSpacing,
    save_dir: PathBuf,
) {
    use serialport::SerialPort;
    port.set_timeout(Duration::from_millis(20)).ok();
    let mut sample = "sample".to_string();
    let mut captured: Option<Volume> = None;
    serve_lines(&mut port, shutdown, OnIdle::Wait, |port, l| {
        let Ok(cmd) = Command::decode(&l) else {
            return ControlFlow::Continue(());
        };
        match cmd {
            Command::SetSampleName(n) => sample = n,
            Command::SetScanOffsets(..) => {}
            Command::StartCaptureVolume => {
                let (timeout, garbage, scale) = {
                    let mut g = lock(w);
                    g.captures += 1;
                    let n = g.captures;
                    let t = g.faults.oct_capture_timeout_at == Some(n);
                    if t {
                        g.faults.oct_capture_timeout_at = None;
                    }
                    let garbage = g.faults.oct_garbage_at == Some(n);
                    if garbage {
                        g.faults.oct_garbage_at = None;
                    }
                    (t, garbage, g.time_scale)
                };
                if timeout {
                    return ControlFlow::Continue(());
                }
                if garbage {
                    let _ = port.write_all(b"\x07Capt\xffureComp\n");
                    return ControlFlow::Continue(());
                }
                // time_scale is a SimState field: clamp it into what a Duration holds.
                let wait = (0.5 * scale).clamp(0.0, 60.0);
                std::thread::sleep(Duration::try_from_secs_f64(wait).unwrap_or_default());
                captured = Some(lock(w).render(size[0], size[1], size[2], spacing));
                let _ = port.write_all(Event::CaptureComplete.encode());
            }
            Command::SaveQueueImages => {
                if let Some(v) = captured.take() {
                    let dir = save_dir.join(&sample);
                    // Like the vendor software: images only (no spacing sidecar).
                    if v.save_bscans(&dir, &sample).is_ok() && std::fs::remove_file(dir.join("volume.toml")).is_ok() {
                        let _ = port.write_all(Event::SaveComplete.encode());
                    }
                }
            }
        }
        ControlFlow::Continue(())
    });
}
