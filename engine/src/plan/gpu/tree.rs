//! The tree round driver: the kernels of `shaders/tree.wgsl` (and `evaluate_shot` on the
//! tree's buffers) dispatched round after round, chunks of rounds per submission, the
//! state and the best path read back per chunk.

use super::batch::{EvalPipeline, RoundParams};
use super::context::GpuContext;
use super::layout::{self, dispatch_grid, TreeBinding};
use super::{GpuError, KernelFile};
use crate::model::kernels::{Candidate, Eval};
use crate::plan::tree::{self, Node, TreeInputs, TreeOutput, TreeParams, TreeState, FIRST_SAMPLES, MAX_DEPTH};

/// The pipelines of one round, by kernel.
struct TreePipelines {
    draw_parents: wgpu::ComputePipeline,
    materialize: wgpu::ComputePipeline,
    aim_prefix: wgpu::ComputePipeline,
    sample_shot: wgpu::ComputePipeline,
    accept: wgpu::ComputePipeline,
    best_node: wgpu::ComputePipeline,
}

/// Sizes a tree's buffers were allocated for; a tree that needs more rebuilds them.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
struct TreeCaps {
    nodes: usize,
    parents: usize,
    cands: usize,
    /// Candidate × sample evaluations per round.
    evals: usize,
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
            evals: (p.parents * p.per_draw * p.samples.max(1)) as usize,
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
            && self.evals >= need.evals
            && self.cells >= need.cells
            && self.material >= need.material
            && self.dirs >= need.dirs
            && self.energies >= need.energies
            && self.probes >= need.probes
    }

    /// The larger of two capacities, field by field.
    fn max(self, o: TreeCaps) -> TreeCaps {
        TreeCaps {
            nodes: self.nodes.max(o.nodes),
            parents: self.parents.max(o.parents),
            cands: self.cands.max(o.cands),
            evals: self.evals.max(o.evals),
            cells: self.cells.max(o.cells),
            material: self.material.max(o.material),
            dirs: self.dirs.max(o.dirs),
            energies: self.energies.max(o.energies),
            probes: self.probes.max(o.probes),
        }
    }

    /// Bytes of the buffer bound at `b`.
    fn bytes(&self, b: TreeBinding) -> u64 {
        let n = |count: usize, elem: usize| (count.max(1) * elem) as u64;
        let node = std::mem::size_of::<Node>();
        match b {
            TreeBinding::Params => std::mem::size_of::<TreeParams>() as u64,
            TreeBinding::Target | TreeBinding::Constraint | TreeBinding::Root => n(self.cells, 4),
            TreeBinding::Material => n(self.material, 4),
            TreeBinding::Tilts => n(self.dirs, 8),
            TreeBinding::Dirs => n(self.dirs, 16),
            TreeBinding::Energies => n(self.energies, 8),
            TreeBinding::Probes => n(self.probes, 16),
            TreeBinding::Nodes => n(self.nodes, node),
            TreeBinding::State => std::mem::size_of::<TreeState>() as u64,
            TreeBinding::Wsum => n(self.nodes, 4),
            TreeBinding::Slots => n(2 * self.parents, 4),
            TreeBinding::SlotLo => n(self.parents, 4),
            TreeBinding::Paths => n(self.parents * MAX_DEPTH, 4),
            TreeBinding::Surfaces => n(self.parents * self.cells, 4),
            TreeBinding::AimCum => n(self.parents * self.material, 4),
            TreeBinding::Cands => n(self.cands, std::mem::size_of::<Candidate>()),
            TreeBinding::Evals => n(self.evals, std::mem::size_of::<Eval>()),
            TreeBinding::BestPath => n(MAX_DEPTH + 1, node),
            TreeBinding::Slopes => n(self.cells, 16),
        }
    }
}

/// Device buffers of one tree (reused by later trees that fit).
struct TreeBuffers {
    caps: TreeCaps,
    /// The buffers of `tree.wgsl`, in [`TreeBinding`] order.
    bound: Vec<wgpu::Buffer>,
    /// `evaluate_shot`'s extra inputs: its `RoundParams` and the ROI.
    round_params: wgpu::Buffer,
    roi: wgpu::Buffer,
    /// The state (first 48 bytes) and the best path (at [`PATH_OFFSET`]).
    readback: wgpu::Buffer,
    tree_bind: wgpu::BindGroup,
    eval_bind: wgpu::BindGroup,
}

impl TreeBuffers {
    fn get(&self, b: TreeBinding) -> &wgpu::Buffer {
        &self.bound[b as usize]
    }
}

/// Offset of the best path in the readback buffer (after the state, aligned).
const PATH_OFFSET: u64 = 256;
/// Bytes of the best path as `best_node` writes it: the path, then the node.
const PATH_BYTES: u64 = ((MAX_DEPTH + 1) * std::mem::size_of::<Node>()) as u64;
const STATE_BYTES: u64 = std::mem::size_of::<TreeState>() as u64;

/// The tree kernels on one device.
pub struct TreeDriver {
    layout: wgpu::BindGroupLayout,
    pipelines: TreePipelines,
    bufs: Option<TreeBuffers>,
}

impl TreeDriver {
    /// Compiles `shaders/tree.wgsl`.
    pub fn new(device: &wgpu::Device) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("tree"),
            source: wgpu::ShaderSource::Wgsl(KernelFile::Tree.source().into()),
        });
        let layout = layout::bind_group_layout(device, "tree", &TreeBinding::ALL.map(TreeBinding::decl));
        let p = |entry: &str| layout::pipeline(device, &module, &layout, entry);
        let pipelines = TreePipelines {
            draw_parents: p("draw_parents"),
            materialize: p("materialize"),
            aim_prefix: p("aim_prefix"),
            sample_shot: p("sample_shot"),
            accept: p("accept"),
            best_node: p("best_node"),
        };
        TreeDriver {
            layout,
            pipelines,
            bufs: None,
        }
    }

    fn ensure(&mut self, ctx: &GpuContext, eval: &EvalPipeline, inp: &TreeInputs) {
        let need = TreeCaps::of(inp);
        if self.bufs.as_ref().is_some_and(|b| b.caps.covers(&need)) {
            return;
        }
        // Grow generously so the next trees of a run (regrowth, bigger batches) fit.
        let old = self.bufs.as_ref().map(|b| b.caps).unwrap_or_default();
        let mut caps = need.max(old);
        caps.material = caps.material.max(need.cells.min(1 << 16));
        let d = &ctx.device;
        let bound: Vec<wgpu::Buffer> = TreeBinding::ALL
            .iter()
            .map(|&k| {
                let (name, _) = k.decl();
                let extra = match k {
                    TreeBinding::Nodes | TreeBinding::State | TreeBinding::BestPath => wgpu::BufferUsages::COPY_SRC,
                    _ => wgpu::BufferUsages::empty(),
                };
                match k {
                    TreeBinding::Params => layout::uniform(d, name, caps.bytes(k) as usize),
                    _ => layout::storage(d, name, caps.bytes(k), extra),
                }
            })
            .collect();
        let round_params = layout::uniform(d, "tree round params", std::mem::size_of::<RoundParams>());
        let roi = layout::storage(d, "roi", caps.bytes(TreeBinding::Target), wgpu::BufferUsages::empty());
        let refs: Vec<&wgpu::Buffer> = bound.iter().collect();
        let tree_bind = layout::bind_group(d, "tree", &self.layout, &refs);
        // evaluate_shot on the tree's buffers: parents = slot surfaces, parent_lo = slot_lo.
        let b = |k: TreeBinding| &bound[k as usize];
        let eval_bind = layout::bind_group(
            d,
            "tree evaluate_shot",
            &eval.layout,
            &[
                &round_params,
                b(TreeBinding::Target),
                b(TreeBinding::Constraint),
                &roi,
                b(TreeBinding::Surfaces),
                b(TreeBinding::SlotLo),
                b(TreeBinding::Cands),
                b(TreeBinding::Evals),
                b(TreeBinding::Slopes),
            ],
        );
        self.bufs = Some(TreeBuffers {
            caps,
            readback: layout::readback(d, "tree readback", PATH_OFFSET + PATH_BYTES),
            bound,
            round_params,
            roi,
            tree_bind,
            eval_bind,
        });
    }

    /// Every node of the last tree grown (for the parity tests).
    pub fn read_nodes(&self, ctx: &GpuContext, n: usize) -> Result<Vec<Node>, GpuError> {
        let Some(b) = &self.bufs else { return Ok(Vec::new()) };
        let bytes = (n * std::mem::size_of::<Node>()) as u64;
        let rb = layout::readback(&ctx.device, "nodes readback", bytes);
        ctx.read_back(b.get(TreeBinding::Nodes), &rb, bytes)
    }

    /// Grows a whole tree on the device.
    pub fn grow_tree(
        &mut self,
        ctx: &GpuContext,
        eval: &EvalPipeline,
        inp: &TreeInputs,
    ) -> Result<TreeOutput, GpuError> {
        self.grow_tree_from(
            ctx,
            eval,
            inp,
            &[inp.root_node],
            tree::initial_state(&inp.root_node),
            None,
        )
    }

    /// [`TreeDriver::grow_tree`] continued from `init_nodes` and `init_state`, for at most
    /// `rounds_limit` rounds when given (for the per-round parity tests).
    pub fn grow_tree_from(
        &mut self,
        ctx: &GpuContext,
        eval: &EvalPipeline,
        inp: &TreeInputs,
        init_nodes: &[Node],
        init_state: TreeState,
        rounds_limit: Option<usize>,
    ) -> Result<TreeOutput, GpuError> {
        ctx.check()?;
        let p = inp.params;
        if p.parents as usize > 64 || p.n_cells.div_ceil(64) > 65_535 || p.nodes_max < 2 {
            return Err(ctx.fail(format!(
                "tree too large for the device kernels ({} parents, {} cells)",
                p.parents, p.n_cells
            )));
        }
        self.ensure(ctx, eval, inp);
        let b = self.bufs.as_ref().ok_or_else(|| ctx.fail("tree buffers missing"))?;
        let q = &ctx.queue;
        let n_cands = (p.parents * p.per_draw) as usize;
        let rp = RoundParams::new(
            p.grid,
            p.model,
            p.lambda,
            p.z_hi,
            n_cands,
            p.n_cells as usize,
            &inp.robust,
        );
        q.write_buffer(&b.round_params, 0, bytemuck::bytes_of(&rp));
        q.write_buffer(&b.roi, 0, bytemuck::cast_slice(&inp.roi));
        let up = |k: TreeBinding, bytes: &[u8]| {
            if !bytes.is_empty() {
                q.write_buffer(b.get(k), 0, bytes)
            }
        };
        up(TreeBinding::Params, bytemuck::bytes_of(&p));
        up(TreeBinding::Target, bytemuck::cast_slice(&inp.target));
        up(TreeBinding::Constraint, bytemuck::cast_slice(&inp.constraint));
        up(TreeBinding::Root, bytemuck::cast_slice(&inp.root));
        up(TreeBinding::Material, bytemuck::cast_slice(&inp.material));
        up(TreeBinding::Tilts, bytemuck::cast_slice(&inp.tilts));
        up(TreeBinding::Dirs, bytemuck::cast_slice(&inp.dirs));
        up(TreeBinding::Energies, bytemuck::cast_slice(&inp.energies));
        up(TreeBinding::Probes, bytemuck::cast_slice(&inp.probes));
        up(TreeBinding::Slopes, bytemuck::cast_slice(&inp.slopes));
        up(TreeBinding::Nodes, bytemuck::cast_slice(init_nodes));
        up(TreeBinding::State, bytemuck::bytes_of(&init_state));
        let (gx, gy) = dispatch_grid(n_cands as u32);
        // Samples in two passes: the first two of every candidate, then the rest of those
        // still feasible (`evaluate_rest` returns at once for a rejected candidate).
        let ns = p.samples.max(1) as usize;
        let first = ns.min(FIRST_SAMPLES);
        let (fx, fy) = dispatch_grid((n_cands * first) as u32);
        let (rx, ry) = dispatch_grid((n_cands * (ns - first)) as u32);
        let cell_groups = p.n_cells.div_ceil(64);
        // Enough rounds for a tree whose candidates all become nodes, then more chunks of
        // the same size while the tree is not done.
        let mut chunk = ((p.nodes_max as usize - 1).div_ceil(n_cands.max(1)) + 1).max(2);
        let mut max_rounds = p.max_evals as usize + 1;
        if let Some(r) = rounds_limit {
            chunk = r;
            max_rounds = r;
        }
        let k = &self.pipelines;
        let mut rounds = 0usize;
        loop {
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("tree") });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("tree rounds"),
                    timestamp_writes: None,
                });
                for _ in 0..chunk {
                    pass.set_bind_group(0, &b.tree_bind, &[]);
                    pass.set_pipeline(&k.draw_parents);
                    pass.dispatch_workgroups(1, 1, 1);
                    pass.set_pipeline(&k.materialize);
                    pass.dispatch_workgroups(cell_groups, p.parents, 1);
                    pass.set_pipeline(&k.aim_prefix);
                    pass.dispatch_workgroups(p.parents, 1, 1);
                    pass.set_pipeline(&k.sample_shot);
                    pass.dispatch_workgroups(gx, gy, 1);
                    pass.set_bind_group(0, &b.eval_bind, &[]);
                    pass.set_pipeline(&eval.first);
                    pass.dispatch_workgroups(fx, fy, 1);
                    if ns > first {
                        pass.set_pipeline(&eval.rest);
                        pass.dispatch_workgroups(rx, ry, 1);
                    }
                    pass.set_bind_group(0, &b.tree_bind, &[]);
                    pass.set_pipeline(&k.accept);
                    pass.dispatch_workgroups(1, 1, 1);
                }
                pass.set_bind_group(0, &b.tree_bind, &[]);
                pass.set_pipeline(&k.best_node);
                pass.dispatch_workgroups(1, 1, 1);
            }
            enc.copy_buffer_to_buffer(b.get(TreeBinding::State), 0, &b.readback, 0, STATE_BYTES);
            enc.copy_buffer_to_buffer(b.get(TreeBinding::BestPath), 0, &b.readback, PATH_OFFSET, PATH_BYTES);
            q.submit([enc.finish()]);
            rounds += chunk;
            let slice = b.readback.slice(..);
            ctx.map_read(&slice)?;
            let (state, path_nodes) = {
                let view = slice.get_mapped_range().map_err(|e| ctx.fail(e.to_string()))?;
                let state: TreeState = *bytemuck::from_bytes(&view[..STATE_BYTES as usize]);
                let nodes: Vec<Node> =
                    bytemuck::cast_slice(&view[PATH_OFFSET as usize..(PATH_OFFSET + PATH_BYTES) as usize]).to_vec();
                (state, nodes)
            };
            b.readback.unmap();
            if state.done != 0 || rounds >= max_rounds {
                let best = path_nodes[MAX_DEPTH];
                let depth = (best.depth as usize).min(MAX_DEPTH);
                if state.n_nodes as usize > p.nodes_max as usize || state.best >= state.n_nodes {
                    return Err(ctx.fail(format!("device returned an inconsistent tree state {state:?}")));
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
