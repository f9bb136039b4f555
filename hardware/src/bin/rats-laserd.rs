//! `rats-laserd`: the laser daemon that runs on the laser's Raspberry Pi
//! ([`rats_hardware::laserd`] holds the daemon and documents what it enforces).
//!
//! ```text
//! rats-laserd --output gpio --listen 192.168.1.20:8000 --allow 192.168.1.10 \
//!             --key-file /etc/rats-laserd/key [--deadman-s 0.25] [--max-on-s 2] \
//!             [--min-off-s 0.1] [--duty-max-pct 100] [--pwm-channel 0]
//! rats-laserd --new-key > /etc/rats-laserd/key     # a fresh key (also rig.toml's laser.key)
//! rats-laserd --output sim --listen 127.0.0.1:8000 # the same daemon, a simulated output
//! rats-laserd --output gpio --off                  # switch the output off and exit
//! ```
//!
//! The output is switched off before the port opens, on every signal that ends a process
//! and can be caught (INT, TERM, HUP, QUIT, USR1, USR2, ALRM, VTALRM, PROF, XCPU, XFSZ,
//! PWR, STKFLT, IO), and when the process exits on an error. On the fatal ones (SEGV, BUS,
//! ILL, FPE, ABRT, TRAP, SYS) and on a panic (which aborts: a daemon half-broken does not
//! serve on) the handler writes "0" to the output's sysfs `enable` file with nothing but
//! `write(2)`, then dies of the signal. SIGKILL cannot be caught: run the daemon under
//! systemd (`hardware/systemd/rats-laserd.service`) with `rats-laserd --off` as its stop
//! hook. Under systemd (`NOTIFY_SOCKET`) it reports READY and feeds the service watchdog
//! from its supervisor's tick: a supervisor that hangs or dies stops the feed and systemd
//! kills and restarts it. Events (every emission, stop and switch-off the daemon decided
//! on its own) go to stdout, one JSON object a line, from a thread of their own.

use clap::{Parser, ValueEnum};
use rats_hardware::laser_auth::Key;
use rats_hardware::laserd::{Config, Daemon, Event, Hooks, MemoryOutput, PwmOutput};
use std::io::Write;
use std::net::{IpAddr, SocketAddr, TcpListener};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Which PWM output gates the laser.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Output {
    /// The Raspberry Pi's hardware PWM (needs the `gpio` cargo feature, Linux).
    Gpio,
    /// A simulated output that only records the duty (no hardware is touched).
    Sim,
}

#[derive(Parser)]
#[command(
    name = "rats-laserd",
    version,
    about = "The laser's own safety: a PWM daemon with a deadman, an on-time limit, a duty ceiling and authenticated requests"
)]
struct Args {
    /// The PWM output.
    #[arg(long, value_enum, required_unless_present = "new_key")]
    output: Option<Output>,
    /// Address to serve: the Pi's address on the rig link (rig.toml's default laser.host;
    /// SPEC §10: port 8000). A wildcard (0.0.0.0, ::) needs --allow.
    #[arg(long, default_value = "192.168.1.20:8000")]
    listen: String,
    /// Peers served (the rig's PC), comma-separated or repeated; others are closed at
    /// once. Default: any peer that reaches the listen address.
    #[arg(long, value_delimiter = ',')]
    allow: Vec<IpAddr>,
    /// The shared key (64 hex digits, readable by this user only): `start`, `set_pwm`
    /// and `ack` must prove it. Without one, anyone who reaches the port can fire
    /// (degraded mode, said at start).
    #[arg(long)]
    key_file: Option<PathBuf>,
    /// Print a fresh key and exit.
    #[arg(long)]
    new_key: bool,
    /// The emission's owner must send a request at least this often (s).
    #[arg(long, default_value_t = Config::default().deadman_s)]
    deadman_s: f64,
    /// The longest emission (s), whatever the client asks for.
    #[arg(long, default_value_t = Config::default().max_on_s)]
    max_on_s: f64,
    /// The shortest time off between two emissions (s).
    #[arg(long, default_value_t = Config::default().min_off_s)]
    min_off_s: f64,
    /// The highest duty cycle accepted (%).
    #[arg(long, default_value_t = Config::default().duty_max_pct)]
    duty_max_pct: f64,
    /// Let an emission outlive its connection (degraded mode for the reference client,
    /// which opens one connection per request): only the on-time limit ends it.
    #[arg(long)]
    allow_one_shot_clients: bool,
    /// Hardware PWM channel (0 = GPIO 18, 1 = GPIO 19).
    #[arg(long, default_value_t = 0)]
    pwm_channel: u8,
    /// The file a fatal signal writes "0" to (default: the PWM channel's sysfs
    /// `enable`; tests give a plain file).
    #[arg(long, hide = true)]
    emergency_off_file: Option<PathBuf>,
    /// Switch the output off and exit.
    #[arg(long)]
    off: bool,
}

/// The last signal received (0: none).
static SIGNAL: AtomicI32 = AtomicI32::new(0);
/// The emergency off file's descriptor (-1: none).
static EMERGENCY_FD: AtomicI32 = AtomicI32::new(-1);

/// Signals that end a process and can be caught: the main thread shuts down cleanly.
const GRACEFUL: [libc::c_int; 14] = [
    libc::SIGINT,
    libc::SIGTERM,
    libc::SIGHUP,
    libc::SIGQUIT,
    libc::SIGUSR1,
    libc::SIGUSR2,
    libc::SIGALRM,
    libc::SIGVTALRM,
    libc::SIGPROF,
    libc::SIGXCPU,
    libc::SIGXFSZ,
    libc::SIGPWR,
    libc::SIGSTKFLT,
    libc::SIGIO,
];
/// Signals after which nothing of the process can be trusted.
const FATAL: [libc::c_int; 7] = [
    libc::SIGSEGV,
    libc::SIGBUS,
    libc::SIGILL,
    libc::SIGFPE,
    libc::SIGABRT,
    libc::SIGTRAP,
    libc::SIGSYS,
];

extern "C" fn on_signal(sig: libc::c_int) {
    // Async-signal-safe: one atomic store; the main thread switches the output off.
    SIGNAL.store(sig, Ordering::SeqCst);
}

/// Writes "0" to the emergency file and a line to stdout, with `write(2)` only.
fn emergency_off() {
    let fd = EMERGENCY_FD.load(Ordering::SeqCst);
    // SAFETY: write(2) on descriptors this process opened, from static buffers.
    unsafe {
        if fd >= 0 {
            libc::write(fd, b"0\n".as_ptr().cast(), 2);
        }
        let line =
            b"{\"event\":\"fatal\",\"detail\":\"fatal signal or panic: output disabled through its emergency file\"}\n";
        libc::write(1, line.as_ptr().cast(), line.len());
    }
}

extern "C" fn on_fatal(sig: libc::c_int) {
    emergency_off();
    // SAFETY: restoring the default action and re-raising are async-signal-safe.
    unsafe {
        libc::signal(sig, libc::SIG_DFL);
        libc::raise(sig);
    }
}

fn install(sig: libc::c_int, handler: extern "C" fn(libc::c_int)) -> std::io::Result<()> {
    // SAFETY: a zeroed sigaction with a handler that is async-signal-safe is valid; the
    // pointers passed live for the call.
    let rc = unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = handler as *const () as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(sig, &sa, std::ptr::null_mut())
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

fn install_signal_handlers() -> std::io::Result<()> {
    GRACEFUL.iter().try_for_each(|s| install(*s, on_signal))?;
    FATAL.iter().try_for_each(|s| install(*s, on_fatal))?;
    // A panic anywhere aborts (SIGABRT: the emergency off above) rather than leaving a
    // daemon with a dead thread serving on.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("rats-laserd: panic: {info}");
        std::process::abort();
    }));
    Ok(())
}

fn open_emergency(path: &std::path::Path) -> Result<(), String> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|e| e.to_string())?;
    // SAFETY: a NUL-terminated path; the descriptor is kept for the process's life.
    let fd = unsafe { libc::open(c.as_ptr(), libc::O_WRONLY | libc::O_CLOEXEC) };
    if fd < 0 {
        return Err(format!(
            "emergency off file {}: {}",
            path.display(),
            std::io::Error::last_os_error()
        ));
    }
    EMERGENCY_FD.store(fd, Ordering::SeqCst);
    Ok(())
}

fn open_output(a: &Args) -> Result<Box<dyn PwmOutput>, String> {
    match a.output {
        None | Some(Output::Sim) => Ok(Box::new(MemoryOutput::default())),
        #[cfg(all(feature = "gpio", target_os = "linux"))]
        Some(Output::Gpio) => rats_hardware::laserd::gpio::HardwarePwm::open(a.pwm_channel)
            .map(|p| Box::new(p) as Box<dyn PwmOutput>)
            .map_err(|e| format!("hardware PWM channel {}: {e}", a.pwm_channel)),
        #[cfg(not(all(feature = "gpio", target_os = "linux")))]
        Some(Output::Gpio) => Err(format!(
            "--output gpio (PWM channel {}): this build has no GPIO backend; build with `cargo build -p rats-hardware --features gpio` on the Pi (Linux)",
            a.pwm_channel
        )),
    }
}

fn print_event(e: &Event) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{}", e.to_json());
    let _ = out.flush();
}

fn read_key(path: &std::path::Path) -> Result<Key, String> {
    use std::os::unix::fs::PermissionsExt;
    let meta = std::fs::metadata(path).map_err(|e| format!("--key-file {}: {e}", path.display()))?;
    if meta.len() > 4096 {
        return Err(format!(
            "--key-file {}: {} bytes, not a key",
            path.display(),
            meta.len()
        ));
    }
    let mode = meta.permissions().mode();
    if mode & 0o077 != 0 {
        eprintln!(
            "rats-laserd: warning: --key-file {} is readable by others (mode {:o}): chmod 600 it",
            path.display(),
            mode & 0o777
        );
    }
    let text = std::fs::read_to_string(path).map_err(|e| format!("--key-file {}: {e}", path.display()))?;
    Key::from_hex(&text).map_err(|e| format!("--key-file {}: {e}", path.display()))
}

/// `sd_notify(3)`'s datagram to `$NOTIFY_SOCKET`, when systemd gave one; never blocks.
fn notifier() -> Option<impl Fn(&str) + Send + Sync + 'static> {
    use std::os::linux::net::SocketAddrExt;
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::net::{SocketAddr as UnixAddr, UnixDatagram};
    let path = std::env::var_os("NOTIFY_SOCKET")?;
    let bytes = path.as_bytes();
    let addr = match bytes.first() {
        Some(b'@') => UnixAddr::from_abstract_name(&bytes[1..]).ok()?,
        Some(_) => UnixAddr::from_pathname(&path).ok()?,
        None => return None,
    };
    let sock = UnixDatagram::unbound().ok()?;
    sock.set_nonblocking(true).ok()?;
    Some(move |msg: &str| {
        let _ = sock.send_to_addr(msg.as_bytes(), &addr);
    })
}

fn run(a: Args) -> Result<(), String> {
    if a.new_key {
        println!("{}", Key::generate().to_hex());
        return Ok(());
    }
    // Handlers first: a signal that arrives while the output is opened still ends in off.
    install_signal_handlers().map_err(|e| format!("signal handlers: {e}"))?;
    let mut out = open_output(&a)?;
    if a.off {
        out.off().map_err(|e| format!("switching the output off: {e}"))?;
        print_event(&Event {
            t_s: 0.0,
            kind: "off",
            detail: format!("{} switched off (--off)", out.describe()),
        });
        return Ok(());
    }
    if let Some(p) = a.emergency_off_file.clone().or_else(|| out.emergency_off_file()) {
        if let Err(e) = open_emergency(&p) {
            eprintln!(
                "rats-laserd: warning: {e}: a fatal signal cannot switch the output off (ExecStopPost still does)"
            );
        }
    }
    let listen: SocketAddr = a
        .listen
        .parse()
        .map_err(|e| format!("--listen {}: {e} (give IP:PORT)", a.listen))?;
    if listen.ip().is_unspecified() && a.allow.is_empty() {
        return Err(format!(
            "--listen {listen} serves every network: give --allow with the rig PC's address, or listen on the rig link's address"
        ));
    }
    let cfg = Config {
        deadman_s: a.deadman_s,
        max_on_s: a.max_on_s,
        min_off_s: a.min_off_s,
        duty_max_pct: a.duty_max_pct,
        allow_one_shot_clients: a.allow_one_shot_clients,
        key: a.key_file.as_deref().map(read_key).transpose()?,
        allow: a.allow.clone(),
        ..Config::default()
    };
    cfg.validate()?;
    // Off before the port opens: a Pi rebooted mid-emission starts dark.
    out.off()
        .map_err(|e| format!("switching the output off at start: {e}"))?;
    let listener = TcpListener::bind(listen)
        .map_err(|e| format!("listen on {listen}: {e} (is this the Pi's address on the rig link? --listen sets it)"))?;
    let notify = notifier().map(Arc::new);
    // The service watchdog, fed from the supervisor's tick at most every 100 ms.
    let tick: Option<Arc<dyn Fn() + Send + Sync>> = notify.clone().map(|n| {
        let last = Mutex::new(Instant::now() - Duration::from_secs(1));
        Arc::new(move || {
            let mut l = last.lock().unwrap_or_else(|p| p.into_inner());
            if l.elapsed() >= Duration::from_millis(100) {
                n("WATCHDOG=1");
                *l = Instant::now();
            }
        }) as Arc<dyn Fn() + Send + Sync>
    });
    let hooks = Hooks {
        events: Arc::new(print_event),
        request: None,
        tick,
    };
    let mut daemon =
        Daemon::start(listener, cfg, out, hooks).map_err(|e| format!("starting the daemon on {listen}: {e}"))?;
    if let Some(n) = &notify {
        n("READY=1");
    }
    loop {
        let sig = SIGNAL.load(Ordering::SeqCst);
        if sig != 0 {
            if let Some(n) = &notify {
                n("STOPPING=1");
            }
            daemon.shutdown(&format!("signal {sig}"));
            return Ok(());
        }
        if let Some(f) = daemon.fatal() {
            daemon.shutdown("fatal error");
            return Err(f);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rats-laserd: error: {e}");
            ExitCode::from(2)
        }
    }
}
