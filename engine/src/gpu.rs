//! The GPU backend: the kernels of `shaders/` run through wgpu.
//!
//! One [`GpuContext`] (device, queue, pipelines, buffers) is built once and reused across
//! rounds, trees and replans; buffers grow when a tree or batch needs more room.
//!
//! Planning ([`GpuContext::grow_tree`]): the whole tree lives on the device. The host uploads
//! the tree's inputs once (objective, constraint, ROI, root surface, sampling tables, the
//! root node), then encodes chunks of rounds — `draw_parents`, `materialize`, `aim_prefix`,
//! `sample_shots`, `evaluate_shot`, `accept` per round, `best_node` at the end of a chunk —
//! in one submission each, and reads back 48 bytes of counters plus the best path (≤ 16 KiB)
//! per chunk. A chunk holds enough rounds for a tree whose candidates all become nodes, so
//! a tree usually takes one submission and one readback.
//!
//! Batches ([`GpuContext::evaluate`]): `evaluate_shot` alone on uploaded parents and
//! candidates, for the batch benchmarks and the per-kernel parity tests.
//!
//! Precision: WGSL has no f64; both backends accumulate costs in f32 and differ only in the
//! last bits of `exp`, `pow`, `sqrt` and in fused multiply–adds the device may form. Costs
//! agree within 1e-4 relative (measured ≤ 3e-7 on lavapipe); see `tree.rs` for what that
//! means for whole trees, and the parity tests below.

use crate::kernels::{GridInfo, KShot, Model, ShotEval};
use crate::planner::{Candidate, CpuEvaluator, Evaluator, ParentView, Problem};
use crate::tree::{self, Node as TreeNode, TreeCandidate, TreeEval, TreeInputs, TreeOutput, TreeParams, TreeState};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// The WGSL source of a kernel: `common.wgsl` followed by the kernel file.
pub fn kernel_source(kernel: &str) -> String {
    let common = include_str!("../../shaders/common.wgsl");
    let body = match kernel {
        "evaluate_shot" => include_str!("../../shaders/evaluate_shot.wgsl"),
        "tree" => include_str!("../../shaders/tree.wgsl"),
        other => panic!("no kernel named {other}"),
    };
    format!("{common}\n{body}")
}

/// A candidate as the shader reads it. WGSL twin: `struct Candidate` in `common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuCandidate {
    /// The shot.
    pub shot: KShot,
    /// Parent slot.
    pub slot: u32,
    /// Padding.
    pub _pad: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<GpuCandidate>() == 48);

/// One result as the shader writes it. WGSL twin: `struct Eval` in `common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuEval {
    /// Cost change (f32).
    pub delta_sum_sq: f32,
    /// Lowest new height, or `Z_NONE` (3e38) when nothing changed.
    pub z_min_mm: f32,
    /// 1 = feasible.
    pub feasible: u32,
    /// Padding.
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<GpuEval>() == 16);

/// Per-dispatch constants. WGSL twin: `struct RoundParams` in `common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RoundParams {
    /// Grid.
    pub grid: GridInfo,
    /// Crater model.
    pub model: Model,
    /// Overcut weight.
    pub lambda: f32,
    /// Upper height bound of the tree.
    pub z_hi: f32,
    /// Candidates in this dispatch.
    pub n_cands: u32,
    /// Cells per surface.
    pub n_cells: u32,
}
const _: () = assert!(std::mem::size_of::<RoundParams>() == 80);

/// Why the GPU backend could not be used.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter of the required kind.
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

/// Which adapters a context may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterKind {
    /// Any adapter, software (lavapipe/llvmpipe) included.
    Any,
    /// Only a hardware GPU (discrete, integrated or virtual).
    Hardware,
}

struct Buffers {
    /// Host copies of the uploaded static fields: re-uploaded when a problem differs.
    statics: (Vec<f32>, Vec<f32>, Vec<f32>),
    target: wgpu::Buffer,
    constraint: wgpu::Buffer,
    roi: wgpu::Buffer,
    parents: wgpu::Buffer,
    parent_lo: wgpu::Buffer,
    cands: wgpu::Buffer,
    evals: wgpu::Buffer,
    readback: wgpu::Buffer,
}

/// Device, queue, pipeline and reusable buffers.
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    pipeline: wgpu::ComputePipeline,
    params: wgpu::Buffer,
    buffers: Option<Buffers>,
    tree: Option<TreeGpu>,
    error: Arc<Mutex<Option<String>>>,
}

/// Workgroups (x, y) for `n` invocations of a 64-wide kernel that computes its index as
/// `gid.x + gid.y * num_workgroups.x * 64` (x is capped at the 65 535 limit).
fn dispatch_grid(n: u32) -> (u32, u32) {
    let groups = n.div_ceil(64).max(1);
    let gx = groups.min(65_535);
    (gx, groups.div_ceil(gx))
}

fn storage(device: &wgpu::Device, label: &str, bytes: u64, extra: wgpu::BufferUsages) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(16),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra,
        mapped_at_creation: false,
    })
}

impl GpuContext {
    /// Opens the first adapter of the given kind (high-performance preference).
    pub fn new(kind: AdapterKind) -> Result<Self, GpuError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let pick = |a: &wgpu::Adapter| {
            let t = a.get_info().device_type;
            let compute = a
                .get_downlevel_capabilities()
                .flags
                .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS);
            compute && (kind == AdapterKind::Any || t != wgpu::DeviceType::Cpu)
        };
        let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::Cpu => 4,
        };
        let seen: Vec<String> = adapters
            .iter()
            .map(|a| {
                format!(
                    "{} ({:?}, {:?})",
                    a.get_info().name,
                    a.get_info().device_type,
                    a.get_info().backend
                )
            })
            .collect();
        let adapter = adapters.into_iter().filter(pick).min_by_key(rank).ok_or_else(|| {
            let what = if kind == AdapterKind::Hardware {
                " that is a hardware GPU"
            } else {
                ""
            };
            let seen = if seen.is_empty() {
                String::from("; wgpu saw none")
            } else {
                format!("; wgpu saw: {}", seen.join(", "))
            };
            GpuError::NoAdapter(format!("{what}{seen}"))
        })?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("rats"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits {
                max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
                max_buffer_size: limits.max_buffer_size,
                max_storage_buffers_per_shader_stage:
                    TREE_STORAGE_BUFFERS.min(limits.max_storage_buffers_per_shader_stage),
                ..wgpu::Limits::downlevel_defaults()
            },
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| GpuError::Device {
            adapter: info.name.clone(),
            message: e.to_string(),
        })?;
        let error = Arc::new(Mutex::new(None));
        let sink = error.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert(e.to_string());
        }));
        let sink = error.clone();
        device.set_device_lost_callback(move |reason, msg| {
            sink.lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert(format!("device lost ({reason:?}): {msg}"));
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("evaluate_shot"),
            source: wgpu::ShaderSource::Wgsl(kernel_source("evaluate_shot").into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("evaluate_shot"),
            layout: None,
            module: &module,
            entry_point: Some("evaluate_shot"),
            compilation_options: Default::default(),
            cache: None,
        });
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: std::mem::size_of::<RoundParams>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let ctx = GpuContext {
            device,
            queue,
            info,
            pipeline,
            params,
            buffers: None,
            tree: None,
            error,
        };
        ctx.check()?;
        Ok(ctx)
    }

    /// Adapter name and type, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Cpu)`.
    pub fn adapter(&self) -> String {
        format!("{} ({:?})", self.info.name, self.info.device_type)
    }

    /// True for a software adapter.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    fn check(&self) -> Result<(), GpuError> {
        match self.error.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(message) => Err(GpuError::Dispatch {
                adapter: self.info.name.clone(),
                message,
            }),
            None => Ok(()),
        }
    }

    /// Maps `slice` for reading and waits for it: the one place a readback blocks, fails on
    /// a device error (lost device, out of memory, validation) instead of returning data.
    fn map_read(&self, slice: &wgpu::BufferSlice) -> Result<(), GpuError> {
        let fail = |message: String| GpuError::Dispatch {
            adapter: self.info.name.clone(),
            message,
        };
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| fail(e.to_string()))?;
        rx.recv()
            .map_err(|e| fail(e.to_string()))?
            .map_err(|e| fail(e.to_string()))?;
        self.check()
    }

    fn ensure(&mut self, p: &Problem, n_parents: usize, n_cands: usize) {
        let n = p.target.len();
        let same_statics = |b: &Buffers| b.statics.0 == p.target && b.statics.1 == p.constraint && b.statics.2 == p.roi;
        let parents_bytes = (n * n_parents * 4) as u64;
        let cands_bytes = (n_cands * std::mem::size_of::<GpuCandidate>()) as u64;
        let evals_bytes = (n_cands * std::mem::size_of::<GpuEval>()) as u64;
        let fits = self.buffers.as_ref().is_some_and(|b| {
            same_statics(b)
                && b.parents.size() >= parents_bytes
                && b.cands.size() >= cands_bytes
                && b.evals.size() >= evals_bytes
        });
        if fits {
            return;
        }
        let d = &self.device;
        let grow = |have: Option<u64>, need: u64| need.max(have.unwrap_or(0));
        let old = self.buffers.as_ref();
        let parents_cap = grow(old.map(|b| b.parents.size()), parents_bytes * 2);
        let cands_cap = grow(old.map(|b| b.cands.size()), cands_bytes * 2);
        let evals_cap = grow(old.map(|b| b.evals.size()), evals_bytes * 2);
        let field = |label: &str, data: &[f32]| {
            let b = storage(d, label, (data.len() * 4) as u64, wgpu::BufferUsages::empty());
            self.queue.write_buffer(&b, 0, bytemuck::cast_slice(data));
            b
        };
        // WGSL may assume finite floats: "no constraint" goes up as -3e38, not -inf.
        let constraint: Vec<f32> = p
            .constraint
            .iter()
            .map(|&c| if c.is_finite() { c } else { -3.0e38 })
            .collect();
        let (target, constraint, roi) = match old {
            Some(b) if same_statics(b) => (b.target.clone(), b.constraint.clone(), b.roi.clone()),
            _ => (
                field("target", p.target),
                field("constraint", &constraint),
                field("roi", p.roi),
            ),
        };
        self.buffers = Some(Buffers {
            statics: (p.target.to_vec(), p.constraint.to_vec(), p.roi.to_vec()),
            target,
            constraint,
            roi,
            parents: storage(d, "parents", parents_cap, wgpu::BufferUsages::empty()),
            parent_lo: storage(
                d,
                "parent_lo",
                (n_parents.max(64) * 8) as u64,
                wgpu::BufferUsages::empty(),
            ),
            cands: storage(d, "cands", cands_cap, wgpu::BufferUsages::empty()),
            evals: storage(d, "evals", evals_cap, wgpu::BufferUsages::COPY_SRC),
            readback: d.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: evals_cap.next_multiple_of(16),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
        });
        if self
            .buffers
            .as_ref()
            .is_some_and(|b| b.parent_lo.size() < (n_parents * 4) as u64)
        {
            let b = self.buffers.as_mut().expect("just built");
            b.parent_lo = storage(d, "parent_lo", (n_parents * 8) as u64, wgpu::BufferUsages::empty());
        }
    }

    /// Runs `evaluate_shot` on a batch.
    pub fn evaluate(
        &mut self,
        p: &Problem,
        parents: &[ParentView],
        cands: &[Candidate],
    ) -> Result<Vec<ShotEval>, GpuError> {
        if cands.is_empty() {
            return Ok(Vec::new());
        }
        self.check()?;
        let n = p.target.len();
        self.ensure(p, parents.len(), cands.len());
        let b = self.buffers.as_ref().expect("ensured");
        let params = RoundParams {
            grid: p.grid,
            model: p.model,
            lambda: p.lambda,
            z_hi: p.z_hi,
            n_cands: cands.len() as u32,
            n_cells: n as u32,
        };
        self.queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
        for (k, v) in parents.iter().enumerate() {
            self.queue
                .write_buffer(&b.parents, (k * n * 4) as u64, bytemuck::cast_slice(v.z));
        }
        let lo: Vec<f32> = parents.iter().map(|v| v.z_lo).collect();
        self.queue.write_buffer(&b.parent_lo, 0, bytemuck::cast_slice(&lo));
        let gc: Vec<GpuCandidate> = cands
            .iter()
            .map(|c| GpuCandidate {
                shot: c.shot,
                slot: c.slot,
                _pad: [0; 3],
            })
            .collect();
        self.queue.write_buffer(&b.cands, 0, bytemuck::cast_slice(&gc));
        let layout = self.pipeline.get_bind_group_layout(0);
        let entries: Vec<wgpu::BindGroupEntry> = [
            &self.params,
            &b.target,
            &b.constraint,
            &b.roi,
            &b.parents,
            &b.parent_lo,
            &b.cands,
            &b.evals,
        ]
        .iter()
        .enumerate()
        .map(|(i, buf)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: buf.as_entire_binding(),
        })
        .collect();
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("evaluate_shot"),
            layout: &layout,
            entries: &entries,
        });
        let (gx, gy) = dispatch_grid(cands.len() as u32);
        let bytes = (cands.len() * std::mem::size_of::<GpuEval>()) as u64;
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("round") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("evaluate_shot"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        enc.copy_buffer_to_buffer(&b.evals, 0, &b.readback, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = b.readback.slice(..bytes);
        self.map_read(&slice)?;
        let fail = |message: String| GpuError::Dispatch {
            adapter: self.info.name.clone(),
            message,
        };
        let out = {
            let view = slice.get_mapped_range().map_err(|e| fail(e.to_string()))?;
            let evals: &[GpuEval] = bytemuck::cast_slice(&view);
            evals
                .iter()
                .map(|e| ShotEval {
                    delta_sum_sq: e.delta_sum_sq,
                    z_min_mm: if e.z_min_mm >= 1.0e38 {
                        f32::INFINITY
                    } else {
                        e.z_min_mm
                    },
                    feasible: e.feasible,
                })
                .collect()
        };
        b.readback.unmap();
        Ok(out)
    }
}

/// Storage buffers the tree kernels bind in one stage (`shaders/tree.wgsl`).
const TREE_STORAGE_BUFFERS: u32 = 19;

/// Entry points of `shaders/tree.wgsl`, in `TreeGpu::pipelines` order.
const TREE_KERNELS: [&str; 6] = [
    "draw_parents",
    "materialize",
    "aim_prefix",
    "sample_shots",
    "accept",
    "best_node",
];

/// Offset of the best path in the tree readback buffer (after the 48-byte state).
const PATH_OFFSET: u64 = 256;

/// Sizes a tree's buffers were allocated for; a tree that needs more rebuilds them.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
struct TreeCaps {
    nodes: usize,
    parents: usize,
    cands: usize,
    cells: usize,
    material: usize,
    dirs: usize,
    energies: usize,
    probes: usize,
}

impl TreeCaps {
    fn of(inp: &TreeInputs) -> Self {
        let p = &inp.params;
        TreeCaps {
            nodes: p.nodes_max as usize,
            parents: p.parents as usize,
            cands: (p.parents * p.per_draw) as usize,
            cells: p.n_cells as usize,
            material: inp.material.len().max(1),
            dirs: inp.dirs.len(),
            energies: inp.energies.len(),
            probes: inp.probes.len().max(1),
        }
    }
    fn covers(&self, need: &TreeCaps) -> bool {
        self.nodes >= need.nodes
            && self.parents >= need.parents
            && self.cands >= need.cands
            && self.cells >= need.cells
            && self.material >= need.material
            && self.dirs >= need.dirs
            && self.energies >= need.energies
            && self.probes >= need.probes
    }
}

/// Device buffers of one tree (reused by later trees that fit).
struct TreeBuffers {
    caps: TreeCaps,
    params: wgpu::Buffer,
    round_params: wgpu::Buffer,
    /// In binding order 1..=19 of `tree.wgsl`.
    storage: Vec<wgpu::Buffer>,
    readback: wgpu::Buffer,
    tree_bind: wgpu::BindGroup,
    eval_bind: wgpu::BindGroup,
}

/// Indices into `TreeBuffers::storage` (binding − 1).
mod tb {
    pub const TARGET: usize = 0;
    pub const CONSTRAINT: usize = 1;
    pub const ROOT: usize = 2;
    pub const MATERIAL: usize = 3;
    pub const TILTS: usize = 4;
    pub const DIRS: usize = 5;
    pub const ENERGIES: usize = 6;
    pub const PROBES: usize = 7;
    pub const NODES: usize = 8;
    pub const STATE: usize = 9;
    pub const SLOT_LO: usize = 12;
    pub const SURFACES: usize = 14;
    pub const CANDS: usize = 16;
    pub const EVALS: usize = 17;
    pub const BEST_PATH: usize = 18;
    /// ROI, bound only to `evaluate_shot`.
    pub const ROI: usize = 19;
}

/// Pipelines of the tree kernels.
struct TreeGpu {
    layout: wgpu::BindGroupLayout,
    pipelines: Vec<wgpu::ComputePipeline>,
    bufs: Option<TreeBuffers>,
}

impl TreeGpu {
    fn new(device: &wgpu::Device) -> Self {
        let storage_entry = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for b in 1..=19u32 {
            // 1..=8 tables and fields, 18 evals: read-only; the rest read_write.
            entries.push(storage_entry(b, b <= 8 || b == 18));
        }
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("tree"),
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("tree"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("tree"),
            source: wgpu::ShaderSource::Wgsl(kernel_source("tree").into()),
        });
        let pipelines = TREE_KERNELS
            .iter()
            .map(|name| {
                device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(name),
                    layout: Some(&pl),
                    module: &module,
                    entry_point: Some(name),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .collect();
        TreeGpu {
            layout,
            pipelines,
            bufs: None,
        }
    }
}

impl GpuContext {
    fn tree_buffers(&mut self, inp: &TreeInputs) {
        let need = TreeCaps::of(inp);
        let tree = self.tree.as_mut().expect("tree pipelines built");
        if tree.bufs.as_ref().is_some_and(|b| b.caps.covers(&need)) {
            return;
        }
        // Grow generously so the next trees of a run (regrowth, bigger batches) fit.
        let old = tree.bufs.as_ref().map(|b| b.caps).unwrap_or_default();
        let caps = TreeCaps {
            nodes: need.nodes.max(old.nodes),
            parents: need.parents.max(old.parents),
            cands: need.cands.max(old.cands),
            cells: need.cells.max(old.cells),
            material: need.material.max(old.material).max(need.cells.min(1 << 16)),
            dirs: need.dirs.max(old.dirs),
            energies: need.energies.max(old.energies),
            probes: need.probes.max(old.probes),
        };
        let d = &self.device;
        let sz = |n: usize, elem: usize| (n.max(1) * elem) as u64;
        let node = std::mem::size_of::<TreeNode>();
        let sizes: [(&str, u64, wgpu::BufferUsages); 20] = [
            ("target", sz(caps.cells, 4), wgpu::BufferUsages::empty()),
            ("constraint", sz(caps.cells, 4), wgpu::BufferUsages::empty()),
            ("root", sz(caps.cells, 4), wgpu::BufferUsages::empty()),
            ("material", sz(caps.material, 4), wgpu::BufferUsages::empty()),
            ("tilts", sz(caps.dirs, 4), wgpu::BufferUsages::empty()),
            ("dirs", sz(caps.dirs, 16), wgpu::BufferUsages::empty()),
            ("energies", sz(caps.energies, 8), wgpu::BufferUsages::empty()),
            ("probes", sz(caps.probes, 8), wgpu::BufferUsages::empty()),
            ("nodes", sz(caps.nodes, node), wgpu::BufferUsages::COPY_SRC),
            ("state", 48, wgpu::BufferUsages::COPY_SRC),
            ("wsum", sz(caps.nodes, 4), wgpu::BufferUsages::empty()),
            ("slots", sz(2 * caps.parents, 4), wgpu::BufferUsages::empty()),
            ("slot_lo", sz(caps.parents, 4), wgpu::BufferUsages::empty()),
            (
                "paths",
                sz(caps.parents * tree::MAX_DEPTH, 4),
                wgpu::BufferUsages::empty(),
            ),
            (
                "surfaces",
                sz(caps.parents * caps.cells, 4),
                wgpu::BufferUsages::empty(),
            ),
            (
                "aim_cum",
                sz(caps.parents * caps.material, 4),
                wgpu::BufferUsages::empty(),
            ),
            (
                "cands",
                sz(caps.cands, std::mem::size_of::<TreeCandidate>()),
                wgpu::BufferUsages::empty(),
            ),
            (
                "evals",
                sz(caps.cands, std::mem::size_of::<TreeEval>()),
                wgpu::BufferUsages::empty(),
            ),
            ("best_path", sz(tree::MAX_DEPTH + 1, node), wgpu::BufferUsages::COPY_SRC),
            ("roi", sz(caps.cells, 4), wgpu::BufferUsages::empty()),
        ];
        let storage_bufs: Vec<wgpu::Buffer> = sizes.iter().map(|(l, n, u)| storage(d, l, *n, *u)).collect();
        let uniform = |label: &str, size: usize| {
            d.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        };
        let params = uniform("tree params", std::mem::size_of::<TreeParams>());
        let round_params = uniform("tree round params", std::mem::size_of::<RoundParams>());
        let readback = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("tree readback"),
            size: PATH_OFFSET + ((tree::MAX_DEPTH + 1) * node) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        for (k, b) in storage_bufs.iter().take(19).enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: k as u32 + 1,
                resource: b.as_entire_binding(),
            });
        }
        let tree_bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("tree"),
            layout: &tree.layout,
            entries: &entries,
        });
        // evaluate_shot on the tree's buffers: parents = slot surfaces, parent_lo = slot_lo.
        let eval_layout = self.pipeline.get_bind_group_layout(0);
        let eval_entries: Vec<wgpu::BindGroupEntry> = [
            &round_params,
            &storage_bufs[tb::TARGET],
            &storage_bufs[tb::CONSTRAINT],
            &storage_bufs[tb::ROI],
            &storage_bufs[tb::SURFACES],
            &storage_bufs[tb::SLOT_LO],
            &storage_bufs[tb::CANDS],
            &storage_bufs[tb::EVALS],
        ]
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
        let eval_bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("tree evaluate_shot"),
            layout: &eval_layout,
            entries: &eval_entries,
        });
        tree.bufs = Some(TreeBuffers {
            caps,
            params,
            round_params,
            storage: storage_bufs,
            readback,
            tree_bind,
            eval_bind,
        });
    }

    /// Every node of the last tree grown on the device (for the parity tests).
    #[doc(hidden)]
    pub fn read_nodes(&self, n: usize) -> Result<Vec<TreeNode>, GpuError> {
        let tree = self.tree.as_ref().and_then(|t| t.bufs.as_ref());
        let Some(b) = tree else { return Ok(Vec::new()) };
        let bytes = (n * std::mem::size_of::<TreeNode>()) as u64;
        let rb = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("nodes readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&b.storage[tb::NODES], 0, &rb, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = rb.slice(..);
        self.map_read(&slice)?;
        let view = slice.get_mapped_range().map_err(|e| GpuError::Dispatch {
            adapter: self.info.name.clone(),
            message: e.to_string(),
        })?;
        Ok(bytemuck::cast_slice(&view).to_vec())
    }

    /// Grows a whole tree on the device: the round kernels of `shaders/tree.wgsl` and
    /// `evaluate_shot`, chunks of rounds per submission, 48 bytes read back per chunk and
    /// the best path at the end.
    pub fn grow_tree(&mut self, inp: &TreeInputs) -> Result<TreeOutput, GpuError> {
        self.grow_tree_from(inp, &[inp.root_node], tree::initial_state(&inp.root_node), None)
    }

    /// [`GpuContext::grow_tree`] continued from `nodes` and `state`, for at most `rounds`
    /// rounds when given (for the per-round parity tests).
    #[doc(hidden)]
    pub fn grow_tree_from(
        &mut self,
        inp: &TreeInputs,
        init_nodes: &[TreeNode],
        init_state: TreeState,
        rounds_limit: Option<usize>,
    ) -> Result<TreeOutput, GpuError> {
        self.check()?;
        let p = inp.params;
        let adapter = self.info.name.clone();
        let fail = move |message: String| GpuError::Dispatch {
            adapter: adapter.clone(),
            message,
        };
        if p.parents as usize > 64 || p.n_cells.div_ceil(64) > 65_535 || p.nodes_max < 2 {
            return Err(fail(format!(
                "tree too large for the device kernels ({} parents, {} cells)",
                p.parents, p.n_cells
            )));
        }
        if self.tree.is_none() {
            self.tree = Some(TreeGpu::new(&self.device));
            self.check()?;
        }
        self.tree_buffers(inp);
        let tree = self.tree.as_ref().expect("built");
        let b = tree.bufs.as_ref().expect("ensured");
        let q = &self.queue;
        let n_cands = (p.parents * p.per_draw) as usize;
        q.write_buffer(&b.params, 0, bytemuck::bytes_of(&p));
        let rp = RoundParams {
            grid: p.grid,
            model: p.model,
            lambda: p.lambda,
            z_hi: p.z_hi,
            n_cands: n_cands as u32,
            n_cells: p.n_cells,
        };
        q.write_buffer(&b.round_params, 0, bytemuck::bytes_of(&rp));
        let s = &b.storage;
        q.write_buffer(&s[tb::TARGET], 0, bytemuck::cast_slice(&inp.target));
        q.write_buffer(&s[tb::CONSTRAINT], 0, bytemuck::cast_slice(&inp.constraint));
        q.write_buffer(&s[tb::ROI], 0, bytemuck::cast_slice(&inp.roi));
        q.write_buffer(&s[tb::ROOT], 0, bytemuck::cast_slice(&inp.root));
        if !inp.material.is_empty() {
            q.write_buffer(&s[tb::MATERIAL], 0, bytemuck::cast_slice(&inp.material));
        }
        q.write_buffer(&s[tb::TILTS], 0, bytemuck::cast_slice(&inp.tilts));
        q.write_buffer(&s[tb::DIRS], 0, bytemuck::cast_slice(&inp.dirs));
        q.write_buffer(&s[tb::ENERGIES], 0, bytemuck::cast_slice(&inp.energies));
        q.write_buffer(&s[tb::PROBES], 0, bytemuck::cast_slice(&inp.probes));
        q.write_buffer(&s[tb::NODES], 0, bytemuck::cast_slice(init_nodes));
        q.write_buffer(&s[tb::STATE], 0, bytemuck::bytes_of(&init_state));
        let (gx, gy) = dispatch_grid(n_cands as u32);
        let cell_groups = p.n_cells.div_ceil(64);
        // Enough rounds for a tree whose candidates all become nodes, then more chunks of
        // the same size while the tree is not done.
        let mut chunk = ((p.nodes_max as usize - 1).div_ceil(n_cands.max(1)) + 1).max(2);
        let mut max_rounds = p.max_evals as usize + 1;
        if let Some(r) = rounds_limit {
            chunk = r;
            max_rounds = r;
        }
        let mut rounds = 0usize;
        let path_bytes = ((tree::MAX_DEPTH + 1) * std::mem::size_of::<TreeNode>()) as u64;
        loop {
            let mut enc = self
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("tree") });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("tree rounds"),
                    timestamp_writes: None,
                });
                for _ in 0..chunk {
                    let k = &tree.pipelines;
                    pass.set_bind_group(0, &b.tree_bind, &[]);
                    pass.set_pipeline(&k[0]);
                    pass.dispatch_workgroups(1, 1, 1);
                    pass.set_pipeline(&k[1]);
                    pass.dispatch_workgroups(cell_groups, p.parents, 1);
                    pass.set_pipeline(&k[2]);
                    pass.dispatch_workgroups(p.parents, 1, 1);
                    pass.set_pipeline(&k[3]);
                    pass.dispatch_workgroups(gx, gy, 1);
                    pass.set_bind_group(0, &b.eval_bind, &[]);
                    pass.set_pipeline(&self.pipeline);
                    pass.dispatch_workgroups(gx, gy, 1);
                    pass.set_bind_group(0, &b.tree_bind, &[]);
                    pass.set_pipeline(&k[4]);
                    pass.dispatch_workgroups(1, 1, 1);
                }
                pass.set_bind_group(0, &b.tree_bind, &[]);
                pass.set_pipeline(&tree.pipelines[5]);
                pass.dispatch_workgroups(1, 1, 1);
            }
            enc.copy_buffer_to_buffer(&s[tb::STATE], 0, &b.readback, 0, 48);
            enc.copy_buffer_to_buffer(&s[tb::BEST_PATH], 0, &b.readback, PATH_OFFSET, path_bytes);
            q.submit([enc.finish()]);
            rounds += chunk;
            let slice = b.readback.slice(..);
            self.map_read(&slice)?;
            let (state, path_nodes) = {
                let view = slice.get_mapped_range().map_err(|e| fail(e.to_string()))?;
                let state: TreeState = *bytemuck::from_bytes(&view[..48]);
                let nodes: Vec<TreeNode> =
                    bytemuck::cast_slice(&view[PATH_OFFSET as usize..(PATH_OFFSET + path_bytes) as usize]).to_vec();
                (state, nodes)
            };
            b.readback.unmap();
            if state.done != 0 || rounds >= max_rounds {
                let best = path_nodes[tree::MAX_DEPTH];
                let depth = (best.depth as usize).min(tree::MAX_DEPTH);
                if state.n_nodes as usize > p.nodes_max as usize || state.best >= state.n_nodes {
                    return Err(fail(format!("device returned an inconsistent tree state {state:?}")));
                }
                return Ok(TreeOutput {
                    state,
                    path: path_nodes[..depth].to_vec(),
                    best,
                });
            }
        }
    }
}

/// The GPU backend behind the planner's [`Evaluator`] interface. If a dispatch fails
/// mid-run (device lost, out of memory), it says so on stderr once and evaluates that
/// batch and every later one with the CPU twins: a slower run, never a wrong result.
pub struct GpuEvaluator {
    ctx: Mutex<GpuContext>,
    adapter: String,
    fell_back: AtomicBool,
}

impl GpuEvaluator {
    /// Opens a context on an adapter of the given kind.
    pub fn new(kind: AdapterKind) -> Result<Self, GpuError> {
        let ctx = GpuContext::new(kind)?;
        let adapter = ctx.adapter();
        Ok(GpuEvaluator {
            ctx: Mutex::new(ctx),
            adapter,
            fell_back: AtomicBool::new(false),
        })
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
        let ctx = self.ctx.lock().unwrap_or_else(|e| e.into_inner());
        ctx.error
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(message.to_string());
    }
    /// Runs one batch on the device, returning the error instead of falling back.
    pub fn try_evaluate(
        &self,
        p: &Problem,
        parents: &[ParentView],
        cands: &[Candidate],
    ) -> Result<Vec<ShotEval>, GpuError> {
        self.ctx
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .evaluate(p, parents, cands)
    }
}

impl GpuEvaluator {
    /// See [`GpuContext::grow_tree_from`].
    #[doc(hidden)]
    pub fn try_grow_tree_from(
        &self,
        inputs: &TreeInputs,
        nodes: &[TreeNode],
        state: TreeState,
        rounds: Option<usize>,
    ) -> Result<TreeOutput, GpuError> {
        self.ctx
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .grow_tree_from(inputs, nodes, state, rounds)
    }
    /// Every node of the last device tree (for the parity tests).
    #[doc(hidden)]
    pub fn read_nodes(&self, n: usize) -> Result<Vec<TreeNode>, GpuError> {
        self.ctx.lock().unwrap_or_else(|e| e.into_inner()).read_nodes(n)
    }
    /// Grows one tree on the device, returning the error instead of falling back.
    pub fn try_grow_tree(&self, inputs: &TreeInputs) -> Result<TreeOutput, GpuError> {
        self.ctx.lock().unwrap_or_else(|e| e.into_inner()).grow_tree(inputs)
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
    fn evaluate(&self, p: &Problem, parents: &[ParentView], cands: &[Candidate]) -> Vec<ShotEval> {
        if !self.fell_back() {
            match self.try_evaluate(p, parents, cands) {
                Ok(v) => return v,
                Err(e) => {
                    eprintln!("warning: {e}; continuing on the CPU backend (same kernels, CPU twins)");
                    self.fell_back.store(true, Ordering::Relaxed);
                }
            }
        }
        CpuEvaluator.evaluate(p, parents, cands)
    }
    fn grow_tree(&self, inputs: &TreeInputs) -> TreeOutput {
        if !self.fell_back() {
            match self.try_grow_tree(inputs) {
                Ok(v) => return v,
                Err(e) => {
                    eprintln!("warning: {e}; continuing on the CPU backend (same kernels, CPU twins)");
                    self.fell_back.store(true, Ordering::Relaxed);
                }
            }
        }
        tree::grow_tree_cpu(inputs)
    }
}

#[cfg(test)]
mod tests {
    //! Parity of every kernel with its CPU twin. Set `RATS_REQUIRE_GPU=1` (CI does) to make
    //! a missing adapter a failure; without it the tests report themselves skipped.
    use super::*;
    use crate::heightfield::Grid;
    use crate::kernels::{self, apply_shot};
    use crate::lti::LtiParams;
    use crate::rng::rng_for;
    use crate::scene;
    use rand::Rng as _;

    use super::tests_support::context;

    struct Case {
        grid: Grid,
        parents: Vec<Vec<f32>>,
        lo: Vec<f32>,
        target: Vec<f32>,
        constraint: Vec<f32>,
        roi: Vec<f32>,
        cands: Vec<Candidate>,
    }

    /// Seeded random parents (relief + overlapping tilted craters), a constraint over part
    /// of the grid, and candidates with tilts up to 10°, aims past the grid edges and
    /// energies over the whole range.
    fn case(seed: u64, n_cands: usize) -> Case {
        let grid = Grid::centered(90, 70, 0.1, [0.2, -0.1]);
        let g = GridInfo::from(&grid);
        let lti = LtiParams::default();
        let m = Model::from(&lti);
        let mut rng = rng_for(seed, "gpu-parity", 0);
        let [x0, y0, x1, y1] = grid.bounds_mm().map(|v| v as f32);
        let mut parents = Vec::new();
        for _ in 0..3 {
            let mut z = scene::uneven_surface(grid, 0.1, 1.0, &mut rng).z_mm;
            for _ in 0..25 {
                let s = KShot::new(
                    &lti,
                    [rng.random_range(x0..x1), rng.random_range(y0..y1), 0.0],
                    [rng.random_range(-0.17..0.17), rng.random_range(-0.17..0.17)],
                    rng.random_range(2.0..9.0),
                );
                apply_shot(&g, &m, &mut z, &s, -10.0, 1.0);
            }
            parents.push(z);
        }
        let lo = parents
            .iter()
            .map(|z| z.iter().copied().fold(f32::INFINITY, f32::min))
            .collect();
        let target: Vec<f32> = parents[0].iter().map(|z| z - 1.0).collect();
        let constraint: Vec<f32> = (0..grid.len())
            .map(|i| {
                if i % 90 > 55 {
                    parents[0][i] - 0.8
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        let roi: Vec<f32> = (0..grid.len()).map(|i| if i % 90 > 4 { 1.0 } else { 0.0 }).collect();
        let cands = (0..n_cands)
            .map(|_| {
                let slot = rng.random_range(0..3u32);
                let aim = [
                    rng.random_range(x0 - 0.5..x1 + 0.5),
                    rng.random_range(y0 - 0.5..y1 + 0.5),
                ];
                let z = crate::heightfield::bilinear(&grid, &parents[slot as usize], aim[0], aim[1]);
                let tilt = [rng.random_range(-0.1745..0.1745), rng.random_range(-0.1745..0.1745)];
                Candidate {
                    slot,
                    shot: KShot::new(&lti, [aim[0], aim[1], z], tilt, rng.random_range(1.5..11.05)),
                }
            })
            .collect();
        Case {
            grid,
            parents,
            lo,
            target,
            constraint,
            roi,
            cands,
        }
    }

    fn problem(c: &Case) -> Problem<'_> {
        Problem {
            grid: GridInfo::from(&c.grid),
            model: Model::from(&LtiParams::default()),
            target: &c.target,
            constraint: &c.constraint,
            roi: &c.roi,
            lambda: 2.0,
            z_hi: 1.0,
        }
    }

    fn views(c: &Case) -> Vec<ParentView<'_>> {
        c.parents
            .iter()
            .zip(&c.lo)
            .map(|(z, &z_lo)| ParentView { z, z_lo })
            .collect()
    }

    #[test]
    fn evaluate_shot_matches_its_cpu_twin() {
        let Some(gpu) = context() else { return };
        for (seed, n) in [(1u64, 1usize), (2, 37), (3, 4096), (4, 20_000)] {
            let c = case(seed, n);
            let p = problem(&c);
            let v = views(&c);
            let cpu = CpuEvaluator.evaluate(&p, &v, &c.cands);
            let dev = gpu.try_evaluate(&p, &v, &c.cands).expect("dispatch");
            assert_eq!(cpu.len(), dev.len());
            let parent_sums: Vec<f64> = c
                .parents
                .iter()
                .map(|z| kernels::sum_cost(z, &c.target, &c.roi, 2.0))
                .collect();
            let (mut infeasible, mut flips, mut worst) = (0usize, 0usize, 0.0f64);
            for (k, (a, b)) in cpu.iter().zip(&dev).enumerate() {
                let base = parent_sums[c.cands[k].slot as usize];
                let (ca, cb) = (base + a.delta_sum_sq as f64, base + b.delta_sum_sq as f64);
                let rel = (ca - cb).abs() / ca.abs().max(1.0);
                worst = worst.max(rel);
                assert!(rel <= 1e-4, "seed {seed} cand {k}: cost {ca} vs {cb}");
                assert!(
                    (a.delta_sum_sq - b.delta_sum_sq).abs() <= 1e-4 * a.delta_sum_sq.abs().max(1.0),
                    "seed {seed} cand {k}: delta {} vs {}",
                    a.delta_sum_sq,
                    b.delta_sum_sq
                );
                assert_eq!(a.z_min_mm.is_finite(), b.z_min_mm.is_finite(), "seed {seed} cand {k}");
                if a.z_min_mm.is_finite() {
                    assert!(
                        (a.z_min_mm - b.z_min_mm).abs() < 1e-4,
                        "seed {seed} cand {k}: z_min {} vs {}",
                        a.z_min_mm,
                        b.z_min_mm
                    );
                }
                flips += (a.feasible != b.feasible) as usize;
                infeasible += (a.feasible == 0) as usize;
            }
            assert_eq!(flips, 0, "seed {seed}: feasibility flags differ on {flips} candidates");
            if n >= 4096 {
                assert!(
                    infeasible > n / 50,
                    "seed {seed}: the case must hit the constraint ({infeasible})"
                );
            }
            eprintln!("seed {seed}: {n} candidates, {infeasible} infeasible, worst cost rel. diff {worst:.2e}");
        }
    }

    #[test]
    fn a_failed_dispatch_falls_back_to_the_cpu_and_says_so() {
        let Some(gpu) = context() else { return };
        let c = case(9, 500);
        let (p, v) = (problem(&c), views(&c));
        gpu.inject_fault("device lost (test)");
        let e = gpu.try_evaluate(&p, &v, &c.cands).unwrap_err().to_string();
        assert!(e.contains("device lost (test)") && e.contains("failed"), "{e}");
        gpu.inject_fault("device lost (test)");
        let out = gpu.evaluate(&p, &v, &c.cands);
        assert_eq!(gpu.name(), "gpu-fell-back-to-cpu");
        assert_eq!(
            out,
            CpuEvaluator.evaluate(&p, &v, &c.cands),
            "the fallback result is the CPU twins' result"
        );
    }

    #[test]
    fn a_device_tree_that_fails_mid_run_is_regrown_on_the_cpu_and_says_so() {
        use crate::planner::Planner;
        let Some(gpu) = context() else { return };
        let sc = crate::scenario::test_scenario("[planner]\nnodes = 600\n");
        let scene = sc.build_scene(3).unwrap();
        let planner = Planner::new(&scene, sc.laser().lti_capped(), &sc.file.planner, &gpu);
        let inp = planner.tree_inputs(&scene.z0, 600, 5);
        gpu.inject_fault("out of memory (test)");
        let e = gpu.try_grow_tree(&inp).unwrap_err().to_string();
        assert!(e.contains("out of memory (test)"), "{e}");
        gpu.inject_fault("device lost (test)");
        let plan = planner.plan_tree(&scene.z0, 600, 5);
        assert!(gpu.fell_back() && gpu.name() == "gpu-fell-back-to-cpu");
        let cpu =
            Planner::new(&scene, sc.laser().lti_capped(), &sc.file.planner, &CpuEvaluator).plan_tree(&scene.z0, 600, 5);
        assert_eq!(plan.shots, cpu.shots, "the fallback plan is the CPU twins' plan");
    }

    #[test]
    fn a_context_is_reused_across_changing_problems() {
        let Some(gpu) = context() else { return };
        let a = case(7, 300);
        let b = case(8, 5000);
        for c in [&a, &b, &a] {
            let p = problem(c);
            let v = views(c);
            let cpu = CpuEvaluator.evaluate(&p, &v, &c.cands);
            let dev = gpu.try_evaluate(&p, &v, &c.cands).unwrap();
            for (x, y) in cpu.iter().zip(&dev) {
                assert!((x.delta_sum_sq - y.delta_sum_sq).abs() <= 1e-4 * x.delta_sum_sq.abs().max(1.0));
            }
        }
    }
}

#[cfg(test)]
mod planner_parity {
    //! Planner parity. Each round's kernels agree across backends when they start from the
    //! same tree (tested round by round below). Whole trees agree node for node until the
    //! first near-tie: node costs carry the device's last-bit differences in `exp`, `pow`
    //! and `sqrt`, so a parent draw whose integer weight lands on the other side of a
    //! quantisation step, or a crater that grazes the constraint, can send the two trees
    //! apart; after that they are two samples of the same search. So the contract is: the
    //! same plan where no near-tie occurs (as on these unconstrained seeds), and otherwise
    //! the same quality — best cost within 10 % of the tree's improvement — and, for whole
    //! runs, the same metrics within the plant's noise (see the GPU closing note).
    use super::tests_support::context;
    use crate::planner::{CpuEvaluator, Planner};
    use crate::scenario::test_scenario;

    /// Round by round: both backends start every round from the same tree (the CPU twins'
    /// bits), so each kernel of the round — draw_parents, materialize, aim_prefix,
    /// sample_shots, evaluate_shot, accept — sees the same inputs on both; the round's new
    /// nodes must agree: same parents, energies and tilts, aims within 1e-5 mm, costs within
    /// 1e-5 relative, same counters. Then best_node on the final tree.
    #[test]
    fn each_round_of_the_device_tree_matches_its_cpu_twins() {
        let Some(gpu) = context() else { return };
        let sphere =
            "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.4, 0.0]\nradius_mm = 1.2\ntop_below_surface_mm = 0.4\n";
        let cases = [
            ("", "nodes = 1500"),
            (sphere, "nodes = 1500"),
            // Tiny batches, deep trees.
            ("", "nodes = 300\nbatch = 16\nparents_per_round = 4"),
            // Huge batches: 4096 candidates from 64 parents per round.
            (sphere, "nodes = 9000\nbatch = 4096\nparents_per_round = 64"),
        ];
        let (mut rounds_checked, mut nodes_checked) = (0usize, 0usize);
        // A well that reaches the grid's edges: aims, projections and craters at the border.
        let edge = "name = \"edge\"\n[grid]\nsize_mm = [4.0, 3.0]\n[surface]\nkind = \"uneven\"\n\
                    amplitude_mm = 0.05\ncorrelation_mm = 1.0\n[objective]\nkind = \"rect_well\"\n\
                    size_mm = [4.0, 3.0]\ndepth_mm = 1.0\n[planner]\nnodes = 1200\n";
        let scenarios = cases
            .iter()
            .map(|(extra, settings)| (test_scenario(&format!("{extra}[planner]\n{settings}\n")), *settings))
            .chain(std::iter::once((
                crate::scenario::Scenario::from_toml(edge, "edge.toml", ".".into()).unwrap(),
                "edge-to-edge well",
            )));
        for (sc, settings) in scenarios {
            let scene = sc.build_scene(6).unwrap();
            let params = &sc.file.planner;
            for seed in [1u64, 2] {
                let planner = Planner::new(&scene, sc.laser().lti_capped(), params, &CpuEvaluator);
                let inp = planner.tree_inputs(&scene.z0, params.nodes, seed);
                let mut nodes = vec![inp.root_node];
                let mut st = crate::tree::initial_state(&inp.root_node);
                while st.done == 0 {
                    let (cpu, cpu_nodes) = crate::tree::grow_tree_cpu_from(&inp, nodes.clone(), st, 1);
                    let dev = gpu.try_grow_tree_from(&inp, &nodes, st, Some(1)).expect("device round");
                    let dev_nodes = gpu.read_nodes(dev.state.n_nodes as usize).unwrap();
                    let r = st.rounds;
                    let (a, b) = (cpu.state, dev.state);
                    assert_eq!(
                        (
                            a.n_nodes,
                            a.evaluations,
                            a.rejected,
                            a.rounds,
                            a.done,
                            a.max_depth,
                            a.n_slots
                        ),
                        (
                            b.n_nodes,
                            b.evaluations,
                            b.rejected,
                            b.rounds,
                            b.done,
                            b.max_depth,
                            b.n_slots
                        ),
                        "{settings} seed {seed} round {r}: counters"
                    );
                    for (u, v) in [(a.cost_min, b.cost_min), (a.cost_max, b.cost_max)] {
                        assert!(
                            (u - v).abs() <= 1e-5 * u.abs().max(1.0),
                            "{settings} seed {seed} round {r}: cost range"
                        );
                    }
                    for k in nodes.len()..cpu_nodes.len() {
                        let (x, y) = (&cpu_nodes[k], &dev_nodes[k]);
                        let ctx = format!("{settings} seed {seed} round {r} node {k}:\n cpu {x:?}\n gpu {y:?}");
                        assert_eq!(x.parent, y.parent, "{ctx}");
                        assert_eq!(
                            (x.shot.energy_j, x.tilt_x, x.tilt_y),
                            (y.shot.energy_j, y.tilt_x, y.tilt_y),
                            "{ctx}"
                        );
                        assert!((0..3).all(|c| (x.shot.aim[c] - y.shot.aim[c]).abs() <= 1e-5), "{ctx}");
                        assert!((x.sum_sq - y.sum_sq).abs() <= 1e-5 * x.sum_sq.abs().max(1.0), "{ctx}");
                        assert!((x.z_lo - y.z_lo).abs() <= 1e-5, "{ctx}");
                        assert_eq!(
                            (x.depth, x.shot.dir, x.shot.r_max2),
                            (y.depth, y.shot.dir, y.shot.r_max2),
                            "{ctx}"
                        );
                        nodes_checked += 1;
                    }
                    rounds_checked += 1;
                    nodes = cpu_nodes;
                    st = cpu.state;
                }
                // best_node alone (zero rounds) on the final tree.
                let dev = gpu.try_grow_tree_from(&inp, &nodes, st, Some(0)).expect("best_node");
                let mut cpu_st = st;
                crate::tree::best_node(&nodes, &mut cpu_st);
                assert_eq!(dev.state.best, cpu_st.best, "{settings} seed {seed}: best node");
                assert_eq!(
                    dev.path,
                    crate::tree::path_to(&nodes, cpu_st.best),
                    "{settings} seed {seed}: best path"
                );
            }
        }
        eprintln!("tree parity: {rounds_checked} rounds, {nodes_checked} nodes agree");
        assert!(!gpu.fell_back());
    }

    #[test]
    fn cpu_and_gpu_backends_plan_the_same_tree_or_one_as_good() {
        let Some(gpu) = context() else { return };
        let mut identical = 0;
        for (k, extra) in [
            "",
            "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.4, 0.0]\nradius_mm = 1.2\ntop_below_surface_mm = 0.4\n",
        ]
        .iter()
        .enumerate()
        {
            let sc = test_scenario(&format!("{extra}[planner]\nnodes = 1500\n"));
            let scene = sc.build_scene(6).unwrap();
            let params = &sc.file.planner;
            for seed in [1u64, 2] {
                let cpu = Planner::new(&scene, sc.laser().lti_capped(), params, &CpuEvaluator)
                    .plan_tree(&scene.z0, 1500, seed);
                let dev = Planner::new(&scene, sc.laser().lti_capped(), params, &gpu).plan_tree(&scene.z0, 1500, seed);
                assert_eq!(
                    (cpu.nodes, cpu.evaluations),
                    (dev.nodes, dev.evaluations),
                    "seed {seed}"
                );
                assert!(!dev.shots.is_empty() && dev.best_cost < dev.root_cost);
                if cpu.shots == dev.shots {
                    identical += 1;
                    assert!((cpu.best_cost - dev.best_cost).abs() <= 1e-5 * cpu.best_cost);
                } else {
                    let gain = cpu.root_cost - cpu.best_cost.min(dev.best_cost);
                    assert!(
                        (cpu.best_cost - dev.best_cost).abs() <= 0.1 * gain,
                        "case {k} seed {seed}: best cost {} (cpu) vs {} (gpu), root {}",
                        cpu.best_cost,
                        dev.best_cost,
                        cpu.root_cost
                    );
                }
            }
        }
        // Without a constraint these trees have no near-tie: the plans are identical.
        assert!(identical >= 2, "only {identical} of 4 plans identical");
        assert!(!gpu.fell_back());
    }
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;

    /// The GPU evaluator, or `None` (reported as skipped) when there is no adapter and
    /// `RATS_REQUIRE_GPU` is not `1`.
    pub(crate) fn context() -> Option<GpuEvaluator> {
        match GpuEvaluator::new(AdapterKind::Any) {
            Ok(g) => {
                eprintln!("GPU test on adapter: {}", g.adapter());
                Some(g)
            }
            Err(e) if std::env::var("RATS_REQUIRE_GPU").is_ok_and(|v| v == "1") => {
                panic!("RATS_REQUIRE_GPU=1 but no GPU adapter: {e}")
            }
            Err(e) => {
                eprintln!("SKIPPED (no GPU adapter; set RATS_REQUIRE_GPU=1 to fail instead): {e}");
                None
            }
        }
    }
}
