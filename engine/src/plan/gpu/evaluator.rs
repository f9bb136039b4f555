//! The GPU backend behind the planner's [`Evaluator`] interface, with the fallback: if a
//! dispatch fails mid-run (device lost, out of memory, validation) it says so on stderr
//! once and evaluates that batch or regrows that tree, and every later one, with the CPU
//! twins — a slower run, never a wrong result.

use super::batch::BatchEvaluator;
use super::context::{AdapterKind, GpuContext};
use super::tree::TreeDriver;
use super::GpuError;
use crate::model::kernels::{Candidate, Eval};
use crate::plan::tree::{self, Node, TreeInputs, TreeOutput, TreeState};
use crate::plan::{CpuEvaluator, Evaluator, ParentView, Problem};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};

/// A device with its kernels.
struct Device {
    ctx: GpuContext,
    batch: BatchEvaluator,
    /// Compiled on the first tree.
    tree: Option<TreeDriver>,
}

/// The GPU evaluator.
pub struct GpuEvaluator {
    dev: Mutex<Device>,
    adapter: String,
    fell_back: AtomicBool,
}

impl GpuEvaluator {
    /// Opens a context on an adapter of the given kind.
    pub fn new(kind: AdapterKind) -> Result<Self, GpuError> {
        let ctx = GpuContext::new(kind)?;
        let adapter = ctx.adapter();
        let batch = BatchEvaluator::new(&ctx);
        ctx.check()?;
        Ok(GpuEvaluator {
            dev: Mutex::new(Device { ctx, batch, tree: None }),
            adapter,
            fell_back: AtomicBool::new(false),
        })
    }

    fn device(&self) -> MutexGuard<'_, Device> {
        self.dev.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Adapter name and type.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// True once a failure made it fall back to the CPU twins.
    pub fn fell_back(&self) -> bool {
        self.fell_back.load(Ordering::Relaxed)
    }

    /// Makes the next dispatch fail as a lost device would (for fault tests).
    #[doc(hidden)]
    pub fn inject_fault(&self, message: &str) {
        self.device().ctx.inject_fault(message);
    }

    /// Runs one batch on the device, returning the error instead of falling back.
    pub fn try_evaluate(
        &self,
        p: &Problem,
        parents: &[ParentView],
        cands: &[Candidate],
    ) -> Result<Vec<Eval>, GpuError> {
        let d = &mut *self.device();
        d.batch.evaluate(&d.ctx, p, parents, cands)
    }

    /// Grows one tree on the device, returning the error instead of falling back.
    pub fn try_grow_tree(&self, inputs: &TreeInputs) -> Result<TreeOutput, GpuError> {
        self.try_grow_tree_from(
            inputs,
            &[inputs.root_node],
            tree::initial_state(&inputs.root_node),
            None,
        )
    }

    /// See [`TreeDriver::grow_tree_from`].
    #[doc(hidden)]
    pub fn try_grow_tree_from(
        &self,
        inputs: &TreeInputs,
        nodes: &[Node],
        state: TreeState,
        rounds: Option<usize>,
    ) -> Result<TreeOutput, GpuError> {
        let d = &mut *self.device();
        d.ctx.check()?;
        let driver = d.tree.get_or_insert_with(|| TreeDriver::new(&d.ctx.device));
        d.ctx.check()?;
        driver.grow_tree_from(&d.ctx, d.batch.pipeline(), inputs, nodes, state, rounds)
    }

    /// Every node of the last device tree (for the parity tests).
    #[doc(hidden)]
    pub fn read_nodes(&self, n: usize) -> Result<Vec<Node>, GpuError> {
        let d = &*self.device();
        match &d.tree {
            Some(t) => t.read_nodes(&d.ctx, n),
            None => Ok(Vec::new()),
        }
    }

    fn fall_back(&self, e: &GpuError) {
        eprintln!("warning: {e}; continuing on the CPU backend (same kernels, CPU twins)");
        self.fell_back.store(true, Ordering::Relaxed);
    }
}

impl Evaluator for GpuEvaluator {
    fn name(&self) -> &str {
        if self.fell_back() {
            "gpu-fell-back-to-cpu"
        } else {
            "gpu"
        }
    }

    fn evaluate(&self, p: &Problem, parents: &[ParentView], cands: &[Candidate]) -> Vec<Eval> {
        if !self.fell_back() {
            match self.try_evaluate(p, parents, cands) {
                Ok(v) => return v,
                Err(e) => self.fall_back(&e),
            }
        }
        CpuEvaluator.evaluate(p, parents, cands)
    }

    fn grow_tree(&self, inputs: &TreeInputs) -> TreeOutput {
        if !self.fell_back() {
            match self.try_grow_tree(inputs) {
                Ok(v) => return v,
                Err(e) => self.fall_back(&e),
            }
        }
        tree::grow_tree_cpu(inputs)
    }
}
