//! `rats rig serve --sim`: a simulated rig that real clients can talk to — the UR5e
//! (RTDE, URScript, dashboard), the laser daemon and the OCT's serial line — on
//! loopback until Ctrl-C (or SIGTERM, SIGHUP), with a rig.toml that names them as the
//! lab's devices are named: `rats execute --rig lab --config THAT.toml` runs against it.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use rats_engine::scenario::Scenario;
use rats_hardware::rig_config::RigConfig;
use rats_hardware::sessions::{start_sim, SimRigSpec};
use rats_hardware::sim::SimPorts;
use serialport::SerialPort;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// `rats rig` actions.
#[derive(Subcommand)]
pub enum RigAction {
    /// Serve a simulated rig on loopback and print its endpoints and rig.toml.
    Serve(ServeArgs),
}

/// `rats rig serve` arguments.
#[derive(Args)]
pub struct ServeArgs {
    /// Serve the simulated rig (the only kind this command serves).
    #[arg(long, required = true)]
    sim: bool,
    /// rig.toml whose calibration, robot and laser settings the simulated rig takes
    /// (default: the simulated rig's own, fitted to the scenario's grid).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The scenario whose tissue the simulated world holds.
    #[arg(long, default_value = "small_well")]
    scenario: String,
    /// World seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Pick free ports instead of the lab's (RTDE 30004, script 30002, dashboard 29999,
    /// laser 8000).
    #[arg(long)]
    any_ports: bool,
    /// Also write the rig.toml here.
    #[arg(long, value_name = "FILE")]
    write_config: Option<PathBuf>,
    /// Where the simulated OCT saves B-scans (default: a folder under the system temp).
    #[arg(long)]
    oct_dir: Option<PathBuf>,
}

/// `rats rig`.
pub fn cmd_rig(a: RigAction) -> Result<()> {
    match a {
        RigAction::Serve(s) => serve(s),
    }
}

fn serve(a: ServeArgs) -> Result<()> {
    let base = a.config.as_deref().map(RigConfig::load).transpose()?;
    let sc = Scenario::resolve(&a.scenario)?;
    let scene = sc.build_scene(a.seed)?;
    let oct_dir = a
        .oct_dir
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("rats-sim-oct-{}", std::process::id())));
    let ports = if a.any_ports {
        SimPorts::default()
    } else {
        SimPorts::LAB
    };
    // Real time: clients drive it as they drive the lab.
    let (mut sim, mut rig) = start_sim(SimRigSpec {
        base,
        ports,
        ..SimRigSpec::new(&sc, &scene, a.seed, 1.0, &oct_dir)
    })
    .context("starting the simulated rig (with the lab's ports, --any-ports picks free ones)")?;
    // The OCT's serial line: the pty's device path is the rig.toml's serial port. This
    // process keeps its own end of the slave open (unread) so the line stays up between
    // clients.
    let oct = sim.take_oct_port().context("the simulated OCT's pty")?;
    rig.oct.serial_port = oct.name().context("the simulated OCT's pty has no device path")?;
    rig.oct.save_dir = oct_dir.display().to_string();
    let text = toml::to_string_pretty(&rig).context("serialising rig.toml")?;
    if let Some(p) = &a.write_config {
        // Written whole, then renamed: a reader never sees half a file.
        rig.save(p)?;
    }
    println!(
        "rats rig serve --sim: scenario {} (seed {})\n  RTDE       {}\n  URScript   {}\n  dashboard  {}\n  laser      {} (rats-laserd, simulated output; key in rig.toml laser.key)\n  OCT        {} (115200 8N1)\n  B-scans    {}",
        a.scenario,
        a.seed,
        sim.rtde,
        sim.script,
        sim.dashboard,
        sim.pi,
        rig.oct.serial_port,
        oct_dir.display()
    );
    println!("--- rig.toml ---\n{text}--- end rig.toml ---");
    if let Some(p) = &a.write_config {
        println!("rig.toml written to {}", p.display());
    }
    println!("serving until Ctrl-C");
    use std::io::Write;
    std::io::stdout().flush().ok();
    let quit = Arc::new(AtomicBool::new(false));
    let q = quit.clone();
    ctrlc::set_handler(move || q.store(true, Ordering::SeqCst)).context("signal handler")?;
    while !quit.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
        // The laser daemon's events (refused requests, cut-offs), as the Pi's journal
        // would show them.
        let events: Vec<_> = sim.state().laser_events.drain(..).collect();
        for e in events {
            eprintln!("laser daemon: {}", e.to_json());
        }
    }
    sim.laserd.shutdown("rats rig serve: signal");
    drop(oct);
    eprintln!("rats rig serve: stopped, laser output off");
    Ok(())
}
