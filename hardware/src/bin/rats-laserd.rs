//! `rats-laserd`: the laser daemon that runs on the laser's Raspberry Pi
//! ([`rats_hardware::laserd`] holds the daemon and documents what it enforces).
//!
//! ```text
//! rats-laserd --output gpio [--listen 0.0.0.0:8000] [--deadman-s 0.25] [--max-on-s 2]
//!             [--duty-max-pct 100] [--pwm-channel 0]
//! rats-laserd --output sim          # the same daemon driving a simulated output
//! rats-laserd --output gpio --off   # switch the output off and exit (ExecStopPost=)
//! ```
//!
//! The output is switched off before the port opens, on SIGINT, SIGTERM, SIGHUP and
//! SIGQUIT, and when the process exits on an error. SIGKILL cannot be caught: run the
//! daemon under a service manager with `rats-laserd --off` as its stop hook. Events (every
//! emission, stop and switch-off the daemon decided on its own) go to stdout, one JSON
//! object a line.

use clap::{Parser, ValueEnum};
use rats_hardware::laserd::{Config, Daemon, Event, MemoryOutput, PwmOutput};
use std::io::Write;
use std::net::TcpListener;
use std::process::ExitCode;
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::Arc;
use std::time::Duration;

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
    about = "The laser's own safety: a PWM daemon with a deadman, an on-time limit and a duty ceiling"
)]
struct Args {
    /// The PWM output.
    #[arg(long, value_enum)]
    output: Output,
    /// Address to serve (SPEC §10: port 8000).
    #[arg(long, default_value = "0.0.0.0:8000")]
    listen: String,
    /// The emission's owner must send a request at least this often (s).
    #[arg(long, default_value_t = Config::default().deadman_s)]
    deadman_s: f64,
    /// The longest emission (s), whatever the client asks for.
    #[arg(long, default_value_t = Config::default().max_on_s)]
    max_on_s: f64,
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
    /// Switch the output off and exit.
    #[arg(long)]
    off: bool,
}

/// The last signal received (0: none).
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Async-signal-safe: one atomic store; the main thread switches the output off.
    SIGNAL.store(sig, Ordering::SeqCst);
}

fn install_signal_handlers() -> std::io::Result<()> {
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP, libc::SIGQUIT] {
        // SAFETY: a zeroed sigaction with a handler that only stores an atomic is valid;
        // the pointers passed live for the call.
        let rc = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

fn open_output(a: &Args) -> Result<Box<dyn PwmOutput>, String> {
    match a.output {
        Output::Sim => Ok(Box::new(MemoryOutput::default())),
        #[cfg(all(feature = "gpio", target_os = "linux"))]
        Output::Gpio => rats_hardware::laserd::gpio::HardwarePwm::open(a.pwm_channel)
            .map(|p| Box::new(p) as Box<dyn PwmOutput>)
            .map_err(|e| format!("hardware PWM channel {}: {e}", a.pwm_channel)),
        #[cfg(not(all(feature = "gpio", target_os = "linux")))]
        Output::Gpio => Err(format!(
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

fn run(a: Args) -> Result<(), String> {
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
    let cfg = Config {
        deadman_s: a.deadman_s,
        max_on_s: a.max_on_s,
        duty_max_pct: a.duty_max_pct,
        allow_one_shot_clients: a.allow_one_shot_clients,
        ..Config::default()
    };
    cfg.validate()?;
    // Off before the port opens: a Pi rebooted mid-emission starts dark.
    out.off()
        .map_err(|e| format!("switching the output off at start: {e}"))?;
    let listener = TcpListener::bind(&a.listen).map_err(|e| format!("listen on {}: {e}", a.listen))?;
    let mut daemon = Daemon::start(listener, cfg, out, Arc::new(print_event), None)
        .map_err(|e| format!("starting the daemon on {}: {e}", a.listen))?;
    loop {
        let sig = SIGNAL.load(Ordering::SeqCst);
        if sig != 0 {
            daemon.shutdown(&format!("signal {sig}"));
            return Ok(());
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
