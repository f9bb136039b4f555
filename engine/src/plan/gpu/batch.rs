//! `evaluate_shot` alone on uploaded parents and candidates: the batch path of the
//! benchmarks and the per-kernel parity tests (trees go through [`super::tree`]).

use super::context::GpuContext;
use super::layout::{self, dispatch_grid, EvalBinding};
use super::{GpuError, KernelFile};
use crate::model::kernels::{self, Candidate, Eval, GridInfo, Model, Robustness};
use crate::plan::{ParentView, Problem};

/// Per-dispatch constants of `evaluate_shot`. WGSL twin: `struct RoundParams` in
/// `shaders/common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RoundParams {
    /// Grid.
    pub grid: GridInfo,
    /// Crater model.
    pub model: Model,
    /// Overcut weight.
    pub lambda: f32,
    /// Upper height bound of every parent.
    pub z_hi: f32,
    /// Candidates in this dispatch.
    pub n_cands: u32,
    /// Cells per surface.
    pub n_cells: u32,
    /// The perturbation samples (`samples` = the count evaluated).
    pub robust: Robustness,
}
const _: () = assert!(std::mem::size_of::<RoundParams>() == 128);

impl RoundParams {
    /// The constants of one dispatch over `n_cands` candidates.
    pub fn new(
        grid: GridInfo,
        model: Model,
        lambda: f32,
        z_hi: f32,
        n_cands: usize,
        n_cells: usize,
        robust: &Robustness,
    ) -> Self {
        RoundParams {
            grid,
            model,
            lambda,
            z_hi,
            n_cands: n_cands as u32,
            n_cells: n_cells as u32,
            robust: Robustness {
                samples: robust.sample_count(),
                ..*robust
            },
        }
    }
}

/// The `evaluate_shot` pipeline and its layout (shared with the tree driver, which runs
/// the kernel on the tree's own buffers).
pub struct EvalPipeline {
    /// The layout of `EvalBinding::ALL`.
    pub layout: wgpu::BindGroupLayout,
    /// The pipeline.
    pub pipeline: wgpu::ComputePipeline,
    /// A tree's first pass (`evaluate_first`): samples 0 and 1 of every candidate.
    pub first: wgpu::ComputePipeline,
    /// Its second pass (`evaluate_rest`): the other samples of the candidates the first
    /// two left feasible.
    pub rest: wgpu::ComputePipeline,
}

impl EvalPipeline {
    /// Compiles `shaders/evaluate_shot.wgsl`.
    pub fn new(device: &wgpu::Device) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("evaluate_shot"),
            source: wgpu::ShaderSource::Wgsl(KernelFile::EvaluateShot.source().into()),
        });
        let layout = layout::bind_group_layout(device, "evaluate_shot", &EvalBinding::ALL.map(EvalBinding::decl));
        let pipeline = layout::pipeline(device, &module, &layout, "evaluate_shot");
        let first = layout::pipeline(device, &module, &layout, "evaluate_first");
        let rest = layout::pipeline(device, &module, &layout, "evaluate_rest");
        EvalPipeline {
            layout,
            pipeline,
            first,
            rest,
        }
    }
}

/// The batch path's device buffers, in [`EvalBinding`] order, reused while they fit.
struct BatchBuffers {
    /// Host copies of the uploaded static fields: re-uploaded when a problem differs.
    statics: (Vec<f32>, Vec<f32>, Vec<f32>),
    /// Host copy of the uploaded slopes.
    slopes: Vec<[f32; 4]>,
    buffers: Vec<wgpu::Buffer>,
    readback: wgpu::Buffer,
    bind: wgpu::BindGroup,
}

impl BatchBuffers {
    fn get(&self, b: EvalBinding) -> &wgpu::Buffer {
        &self.buffers[b as usize]
    }
}

/// The batch evaluator.
pub struct BatchEvaluator {
    pipeline: EvalPipeline,
    bufs: Option<BatchBuffers>,
}

impl BatchEvaluator {
    /// Compiles the kernel.
    pub fn new(ctx: &GpuContext) -> Self {
        BatchEvaluator {
            pipeline: EvalPipeline::new(&ctx.device),
            bufs: None,
        }
    }

    /// The pipeline (for the tree driver).
    pub fn pipeline(&self) -> &EvalPipeline {
        &self.pipeline
    }

    fn ensure(&mut self, ctx: &GpuContext, p: &Problem, n_parents: usize, n_evals: usize, n_cands: usize) {
        let n = p.target.len();
        let same_statics = |b: &BatchBuffers| {
            b.statics.0 == p.target && b.statics.1 == p.constraint && b.statics.2 == p.roi && b.slopes == p.slopes
        };
        let need = |b: EvalBinding| -> u64 {
            match b {
                EvalBinding::Params => std::mem::size_of::<RoundParams>() as u64,
                EvalBinding::Target | EvalBinding::Constraint | EvalBinding::Roi => (n * 4) as u64,
                EvalBinding::Parents => (n * n_parents * 4) as u64,
                EvalBinding::ParentLo => (n_parents.max(64) * 4) as u64,
                EvalBinding::Cands => (n_cands * std::mem::size_of::<Candidate>()) as u64,
                EvalBinding::Evals => (n_evals * std::mem::size_of::<Eval>()) as u64,
                EvalBinding::Slopes => (n.max(1) * 16) as u64,
            }
        };
        let fits = self
            .bufs
            .as_ref()
            .is_some_and(|b| same_statics(b) && EvalBinding::ALL.iter().all(|&k| b.get(k).size() >= need(k)));
        if fits {
            return;
        }
        let d = &ctx.device;
        // Grow generously (twice what is needed) so a run's later batches fit.
        let buffers: Vec<wgpu::Buffer> = EvalBinding::ALL
            .iter()
            .map(|&k| {
                let (name, _) = k.decl();
                match k {
                    EvalBinding::Params => layout::uniform(d, name, need(k) as usize),
                    EvalBinding::Evals => layout::storage(d, name, need(k) * 2, wgpu::BufferUsages::COPY_SRC),
                    _ => layout::storage(d, name, need(k) * 2, wgpu::BufferUsages::empty()),
                }
            })
            .collect();
        let upload = |k: EvalBinding, data: &[f32]| {
            ctx.queue
                .write_buffer(&buffers[k as usize], 0, bytemuck::cast_slice(data))
        };
        upload(EvalBinding::Target, p.target);
        upload(EvalBinding::Constraint, &kernels::kernel_constraint(p.constraint));
        upload(EvalBinding::Roi, p.roi);
        if !p.slopes.is_empty() {
            ctx.queue.write_buffer(
                &buffers[EvalBinding::Slopes as usize],
                0,
                bytemuck::cast_slice(p.slopes),
            );
        }
        let refs: Vec<&wgpu::Buffer> = buffers.iter().collect();
        let bind = layout::bind_group(d, "evaluate_shot", &self.pipeline.layout, &refs);
        let readback = layout::readback(d, "evaluate_shot readback", need(EvalBinding::Evals) * 2);
        self.bufs = Some(BatchBuffers {
            statics: (p.target.to_vec(), p.constraint.to_vec(), p.roi.to_vec()),
            slopes: p.slopes.to_vec(),
            buffers,
            readback,
            bind,
        });
    }

    /// Runs `evaluate_shot` on a batch.
    pub fn evaluate(
        &mut self,
        ctx: &GpuContext,
        p: &Problem,
        parents: &[ParentView],
        cands: &[Candidate],
    ) -> Result<Vec<Eval>, GpuError> {
        if cands.is_empty() {
            return Ok(Vec::new());
        }
        ctx.check()?;
        let n = p.target.len();
        let n_evals = cands.len() * p.robust.sample_count() as usize;
        self.ensure(ctx, p, parents.len(), n_evals, cands.len());
        let b = self.bufs.as_ref().ok_or_else(|| ctx.fail("batch buffers missing"))?;
        let params = RoundParams::new(p.grid, p.model, p.lambda, p.z_hi, cands.len(), n, &p.robust);
        let q = &ctx.queue;
        q.write_buffer(b.get(EvalBinding::Params), 0, bytemuck::bytes_of(&params));
        for (k, v) in parents.iter().enumerate() {
            q.write_buffer(
                b.get(EvalBinding::Parents),
                (k * n * 4) as u64,
                bytemuck::cast_slice(v.z),
            );
        }
        let lo: Vec<f32> = parents.iter().map(|v| v.z_lo).collect();
        q.write_buffer(b.get(EvalBinding::ParentLo), 0, bytemuck::cast_slice(&lo));
        q.write_buffer(b.get(EvalBinding::Cands), 0, bytemuck::cast_slice(cands));
        let (gx, gy) = dispatch_grid(n_evals as u32);
        let mut enc = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("batch") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("evaluate_shot"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline.pipeline);
            pass.set_bind_group(0, &b.bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        q.submit([enc.finish()]);
        let bytes = (n_evals * std::mem::size_of::<Eval>()) as u64;
        ctx.read_back(b.get(EvalBinding::Evals), &b.readback, bytes)
    }
}
