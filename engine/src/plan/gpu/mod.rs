//! The GPU backend: the kernels of `shaders/` run through wgpu.
//!
//! | file | job |
//! |---|---|
//! | [`context`] | adapter choice (refusing adapters whose limits cannot hold the tree), device, queue, error capture, readbacks |
//! | [`layout`] | the buffer bindings of each kernel file, one named table used by the bind group layouts and the bind groups |
//! | [`batch`] | `evaluate_shot` alone on uploaded parents and candidates (benchmarks, per-kernel parity) |
//! | [`tree`] | the tree round driver: named pipelines, the tree's device buffers, chunks of rounds per submission |
//! | [`evaluator`] | [`GpuEvaluator`], the planner's [`crate::plan::Evaluator`] on the device, falling back to the CPU twins on a device failure |
//!
//! One context (device, pipelines, buffers) is built once and reused across rounds, trees
//! and replans; buffers grow when a tree or batch needs more room.
//!
//! Planning ([`tree::TreeDriver::grow_tree`]): the whole tree lives on the device. The
//! host uploads the tree's inputs once, then encodes chunks of rounds — `draw_parents`,
//! `materialize`, `aim_prefix`, `sample_shot`, `evaluate_shot`, `accept` per round,
//! `best_node` at the end of a chunk — in one submission each, and reads back the 48-byte
//! state plus the best path (≤ 16 KiB) per chunk. A chunk holds enough rounds for a tree
//! whose candidates all become nodes, so a tree usually takes one submission and one
//! readback.
//!
//! Precision: WGSL has no f64; both backends accumulate costs in f32 and differ only in the
//! last bits of `sqrt`, of the perturbation samples' `log`/`pow` and in fused multiply–adds
//! the device may form (the crater profile is the same f32 polynomial on both:
//! [`crate::model::kernel_math`]). Costs
//! agree within 1e-4 relative (measured ≤ 3e-7 on lavapipe); see [`crate::plan::tree`] for what
//! that means for whole trees, and the parity tests in `gpu/tests.rs`.

pub mod batch;
pub mod context;
pub mod evaluator;
pub mod layout;
pub mod tree;

#[cfg(test)]
mod tests;

pub use context::{AdapterKind, GpuContext};
pub use evaluator::GpuEvaluator;

/// Why the GPU backend could not be used.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter of the required kind, or none whose limits hold the tree.
    #[error("no GPU adapter found{0} (install a Vulkan driver — e.g. Debian's mesa-vulkan-drivers for the software one — or use --backend cpu)")]
    NoAdapter(String),
    /// The device could not be opened.
    #[error("cannot open GPU device {adapter}: {message}")]
    Device {
        /// Adapter name.
        adapter: String,
        /// What wgpu said.
        message: String,
    },
    /// A dispatch failed (device lost, out of memory, validation).
    #[error("GPU dispatch on {adapter} failed: {message}")]
    Dispatch {
        /// Adapter name.
        adapter: String,
        /// What wgpu said.
        message: String,
    },
}

/// The kernel files of `shaders/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelFile {
    /// `shaders/evaluate_shot.wgsl`: the per-candidate evaluation.
    EvaluateShot,
    /// `shaders/tree.wgsl`: the round kernels of a planning tree.
    Tree,
}

impl KernelFile {
    /// The WGSL source: `common.wgsl` followed by the kernel file.
    pub fn source(self) -> String {
        let common = include_str!("../../../../shaders/common.wgsl");
        let body = match self {
            KernelFile::EvaluateShot => include_str!("../../../../shaders/evaluate_shot.wgsl"),
            KernelFile::Tree => include_str!("../../../../shaders/tree.wgsl"),
        };
        format!("{common}\n{body}")
    }
}
