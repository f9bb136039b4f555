//! `--backend auto|cpu|gpu`: the flag; the choice itself is `rats_engine::plan::backend`.

use anyhow::{Context, Result};
use clap::ValueEnum;
pub use rats_engine::plan::backend::Backend;
use rats_engine::plan::backend::BackendChoice;

/// The `--backend` flag.
#[derive(Clone, Copy, ValueEnum)]
pub enum BackendArg {
    /// A hardware GPU if there is one, else the CPU (a software GPU is not faster).
    Auto,
    /// The CPU twins of the kernels, in parallel with rayon.
    Cpu,
    /// The WGSL kernels through wgpu, on any adapter whose limits hold them (software ones included).
    Gpu,
}

/// Opens the backend and says on stderr which one it is.
pub fn open(arg: BackendArg) -> Result<Backend> {
    let choice = match arg {
        BackendArg::Auto => BackendChoice::Auto,
        BackendArg::Cpu => BackendChoice::Cpu,
        BackendArg::Gpu => BackendChoice::Gpu,
    };
    let b = Backend::open(choice).context("--backend gpu")?;
    eprintln!("backend: {} on {}", b.evaluator().name(), b.adapter);
    Ok(b)
}
