//! Growing a whole tree with the CPU twins, and building a tree's inputs from the
//! planner's problem.

use super::cache::SurfaceCache;
use super::{
    accept, aim_prefix, best_node, draw_parents, initial_state, materialize, path_to, sample_shot, Node, TreeInputs,
    TreeOutput, TreeParams, TreeState, MAX_DEPTH,
};
use crate::model::heightfield::Grid;
use crate::model::kernels::{self, Candidate, Eval, Footprint, GridInfo, KernelShot, Model};
use bytemuck::Zeroable;
use rayon::prelude::*;

/// Candidates one rayon task samples and evaluates.
const CANDIDATES_PER_TASK: usize = 8;

/// Grows a whole tree with the CPU twins (rayon over slots and candidates).
pub fn grow_tree_cpu(inp: &TreeInputs) -> TreeOutput {
    grow_tree_cpu_nodes(inp).0
}

/// [`grow_tree_cpu`], also returning every node (for the parity tests).
#[doc(hidden)]
pub fn grow_tree_cpu_nodes(inp: &TreeInputs) -> (TreeOutput, Vec<Node>) {
    grow_tree_cpu_from(inp, vec![inp.root_node], initial_state(&inp.root_node), usize::MAX)
}

/// Continues a tree from `nodes` and `st` for at most `max_rounds` rounds (for the
/// per-round parity tests: both backends start a round from the same bits).
#[doc(hidden)]
pub fn grow_tree_cpu_from(
    inp: &TreeInputs,
    mut nodes: Vec<Node>,
    mut st: TreeState,
    max_rounds: usize,
) -> (TreeOutput, Vec<Node>) {
    let p = &inp.params;
    let np = p.parents as usize;
    let n_cells = p.n_cells as usize;
    let nm = p.n_material as usize;
    let n_cands = np * p.per_draw as usize;
    let ns_k = p.samples.max(1) as usize;
    nodes.reserve(p.nodes_max as usize - nodes.len());
    let mut ran = 0usize;
    // Every buffer is allocated once per tree, none per round or candidate.
    let mut wsum = vec![0u32; p.nodes_max as usize];
    let mut slots = vec![0u32; 2 * np];
    let mut slot_lo = vec![0f32; np];
    let mut paths = vec![0u32; np * MAX_DEPTH];
    let mut surfaces = vec![0f32; np * n_cells];
    let mut aim_cum = vec![0u32; np * nm.max(1)];
    let mut cands = vec![Candidate::zeroed(); n_cands];
    let mut evals = vec![Eval::zeroed(); n_cands * ns_k];
    let mut starts = vec![None; np];
    let mut cache = SurfaceCache::new(n_cells, np, p.nodes_max as usize);
    let constrained = ConstrainedCells::new(&p.grid, &inp.constraint);
    while st.done == 0 && ran < max_rounds {
        ran += 1;
        draw_parents(p, &nodes, &mut st, &mut wsum, &mut slots, &mut slot_lo, &mut paths);
        let ns = st.n_slots as usize;
        for (s, start) in starts[..ns].iter_mut().enumerate() {
            *start = cache.nearest(&nodes, &slots, &paths, s);
            if let Some((e, _)) = *start {
                cache.touch(e, st.rounds);
            }
        }
        surfaces[..ns * n_cells]
            .par_chunks_mut(n_cells)
            .zip(aim_cum[..ns * nm.max(1)].par_chunks_mut(nm.max(1)))
            .enumerate()
            .for_each(|(s, (surf, cum))| {
                let from = starts[s].map(|(e, k)| (cache.surface(e), k));
                materialize(inp, &nodes, &slots, &paths, s, from, surf);
                if nm > 0 {
                    aim_prefix(inp, surf, cum);
                }
            });
        for s in 0..ns {
            cache.insert(slots[s], &surfaces[s * n_cells..(s + 1) * n_cells], st.rounds);
        }
        // Sampling and evaluation fused: one task samples a few candidates and evaluates
        // each under its perturbation samples.
        let st_round = st;
        cands
            .par_chunks_mut(CANDIDATES_PER_TASK)
            .zip(evals.par_chunks_mut(CANDIDATES_PER_TASK * ns_k))
            .enumerate()
            .for_each(|(b, (cs, es))| {
                let mut hot = 0usize;
                for (j, (c, e)) in cs.iter_mut().zip(es.chunks_mut(ns_k)).enumerate() {
                    *c = sample_shot(inp, &st_round, &slots, &surfaces, &aim_cum, b * CANDIDATES_PER_TASK + j);
                    let slot = c.slot as usize;
                    let surf = &surfaces[slot * n_cells..(slot + 1) * n_cells];
                    let (z_lo, g) = (slot_lo[slot], &p.grid);
                    let eval = |k: usize| {
                        let (shot, model) = kernels::perturb(&p.model, &c.shot, &inp.robust, c.rng_key, k as u32);
                        // Under the nominal cost a sample only decides feasibility: one
                        // whose footprint holds no constrained cell cannot cross, and
                        // otherwise `kernels::crosses` decides it exactly from the few
                        // constrained cells its crater can reach. Only a sample that
                        // crosses is evaluated in full (its evaluation fills the rejected
                        // candidate's slots, as on the device).
                        if k > 0 && p.cost_mean == 0 {
                            let free = match Footprint::new(g, &shot, z_lo, p.z_hi) {
                                None => true,
                                Some(fp) => !constrained.any_in((fp.iy0, fp.iy1), fp.columns(g)),
                            };
                            if free
                                || !kernels::crosses(g, &model, surf, &inp.constraint, &inp.slopes, &shot, z_lo, p.z_hi)
                            {
                                return None;
                            }
                        }
                        Some(kernels::evaluate_shot(
                            g,
                            &model,
                            surf,
                            &inp.target,
                            &inp.constraint,
                            &inp.roi,
                            &inp.slopes,
                            &shot,
                            z_lo,
                            p.z_hi,
                            p.lambda,
                        ))
                    };
                    evaluate_samples(e, &mut hot, eval);
                }
            });
        accept(p, &mut st, &mut nodes, &slots, &cands, &evals);
    }
    best_node(&nodes, &mut st);
    let out = TreeOutput {
        state: st,
        path: path_to(&nodes, st.best),
        best: nodes[st.best as usize],
    };
    (out, nodes)
}

/// Evaluates one candidate's samples into `out` (`eval(k)`: sample `k`, or `None` for a
/// sample that cannot cross the constraint and whose cost is not needed: it gets
/// [`Eval::NO_CUT`], feasible), stopping at the first infeasible one: a candidate is
/// feasible only if every sample is, so the rest cannot change whether it joins the tree,
/// and [`accept`] reads nothing else of a rejected candidate (it counts it as rejected
/// either way). The remaining slots get a copy of the infeasible sample's evaluation.
/// `hot` is the sample that last proved a candidate infeasible (in this task); it goes
/// first, since neighbouring candidates tend to fail under the same perturbation. A
/// feasible candidate's samples all run and land in their own slots, so its combined cost
/// is the same bits in any order.
#[inline(always)]
fn evaluate_samples(out: &mut [Eval], hot: &mut usize, eval: impl Fn(usize) -> Option<Eval>) {
    let n = out.len();
    let first = if *hot < n { *hot } else { 0 };
    for i in 0..n {
        // `first`, then 0, 1, … skipping `first`.
        let k = match i {
            0 => first,
            i if i <= first => i - 1,
            i => i,
        };
        let e = eval(k).unwrap_or(Eval::NO_CUT);
        out[k] = e;
        if e.feasible == 0 {
            *hot = k;
            out.fill(e);
            return;
        }
    }
}

/// Which cells carry a constraint, as a summed-area table, so that whether a rectangle
/// holds any is one lookup.
struct ConstrainedCells {
    nx: usize,
    /// `(nx + 1) × (ny + 1)` counts; `sat[y][x]` = constrained cells in rows `< y`, columns `< x`.
    sat: Vec<u32>,
}

impl ConstrainedCells {
    fn new(g: &GridInfo, constraint: &[f32]) -> Self {
        let (nx, ny) = (g.nx as usize, g.ny as usize);
        let mut sat = vec![0u32; (nx + 1) * (ny + 1)];
        for y in 0..ny {
            let mut row = 0u32;
            for x in 0..nx {
                row += (constraint[y * nx + x] > kernels::NO_CONSTRAINT_MM) as u32;
                sat[(y + 1) * (nx + 1) + x + 1] = sat[y * (nx + 1) + x + 1] + row;
            }
        }
        ConstrainedCells { nx, sat }
    }

    /// Whether rows `y0..=y1` × columns `x0..=x1` hold a constrained cell.
    fn any_in(&self, (y0, y1): (u32, u32), (x0, x1): (u32, u32)) -> bool {
        if y1 < y0 || x1 < x0 {
            return false;
        }
        let w = self.nx + 1;
        let (y0, y1, x0, x1) = (y0 as usize, y1 as usize + 1, x0 as usize, x1 as usize + 1);
        self.sat[y1 * w + x1] + self.sat[y0 * w + x0] != self.sat[y0 * w + x1] + self.sat[y1 * w + x0]
    }
}

/// Builds a tree's inputs from the planner's problem.
#[allow(clippy::too_many_arguments)]
pub fn inputs(
    grid: &Grid,
    model: Model,
    lti: &crate::model::lti::LtiParams,
    target: &[f32],
    constraint: &[f32],
    roi: &[f32],
    root: &[f32],
    material: Vec<u32>,
    tilts: Vec<f32>,
    energies: &[f32],
    probes: Vec<[f32; 4]>,
    settings: &TreeSettings,
) -> TreeInputs {
    let (root_lo, root_hi) = root
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &z| (a.min(z), b.max(z)));
    let root_sum = kernels::sum_cost(root, target, roi, settings.lambda) as f32;
    let n_roi = roi.iter().filter(|&&w| w > 0.0).count().max(1) as f32;
    let nodes_max = settings.nodes.max(2) as u32;
    let max_mat = material
        .iter()
        .map(|&c| (root[c as usize] - target[c as usize]).max(0.0))
        .fold(1e-6f32, f32::max) as f64;
    let aim_scale = ((u32::MAX as f64 / 2.0) / (material.len().max(1) as f64 * max_mat)).min(1048576.0);
    let weight_scale = ((u32::MAX as f64 / 2.0) / nodes_max as f64 - 1.0).min(65536.0);
    let power = settings.node_weight_power;
    let int_power = if power.fract() == 0.0 && power <= 64.0 {
        power as u32
    } else {
        0
    };
    // The tilt pairs whose total angle from the vertical is within SPEC §2's 10°
    // (`acos(cos tx · cos ty)`; the per-axis grid alone reaches 14.1° at its corners).
    let mut pairs: Vec<[f32; 2]> = Vec::with_capacity(tilts.len() * tilts.len());
    let mut dirs = Vec::with_capacity(tilts.len() * tilts.len());
    for &tx in &tilts {
        for &ty in &tilts {
            let total = ((tx as f64).cos() * (ty as f64).cos()).clamp(-1.0, 1.0).acos();
            if total > crate::model::shot::TILT_MAX_RAD + 1e-9 {
                continue;
            }
            let v = crate::model::lti::beam_direction(tx, ty);
            pairs.push([tx, ty]);
            dirs.push([v[0], v[1], v[2], 1.0 / v[2].abs()]);
        }
    }
    let nt = pairs.len();
    let energies: Vec<[f32; 2]> = energies
        .iter()
        .map(|&e| [e, KernelShot::new(lti, [0.0; 3], [0.0, 0.0], e).r_max2])
        .collect();
    let [x_min, y_min, x_max, y_max] = grid.bounds_mm().map(|v| v as f32);
    let has_constraint = constraint.iter().any(|c| c.is_finite());
    // Under the nominal cost the samples only decide feasibility: with no constraint
    // anywhere they cannot, and one sample (the nominal one) gives the same tree. Both the
    // tree's constants and the spread every backend draws from say so.
    let robust = if settings.cost_mean || has_constraint {
        settings.robust
    } else {
        crate::model::kernels::Robustness {
            samples: 1,
            ..settings.robust
        }
    };
    let params = TreeParams {
        grid: GridInfo::from(grid),
        model,
        lambda: settings.lambda,
        z_hi: root_hi,
        n_cells: root.len() as u32,
        n_material: material.len() as u32,
        nodes_max,
        parents: settings.parents as u32,
        per_draw: settings.per_draw as u32,
        max_evals: settings.max_evals.min(u32::MAX as u64) as u32,
        seed_lo: settings.seed as u32,
        seed_hi: (settings.seed >> 32) as u32,
        weight_power: power as f32,
        weight_int_power: int_power,
        weight_scale: weight_scale as f32,
        aim_scale: aim_scale as f32,
        n_roi,
        normalize: settings.normalize as u32,
        n_tilt_pairs: nt as u32,
        n_energies: energies.len() as u32,
        n_probes: probes.len() as u32,
        has_constraint: has_constraint as u32,
        inv_a_j_per_mm: (1.0 / lti.a_mm_per_j) as f32,
        phi_j: lti.phi_j as f32,
        spread_j: settings.spread_j,
        uniform_frac: settings.uniform_frac,
        inv_spacing: (1.0 / grid.spacing_mm) as f32,
        x_min,
        y_min,
        x_max,
        y_max,
        inv_energy_step: if energies.len() > 1 {
            let step = (energies[energies.len() - 1][0] - energies[0][0]) / (energies.len() - 1) as f32;
            if step > 0.0 {
                1.0 / step
            } else {
                0.0
            }
        } else {
            0.0
        },
        samples: robust.sample_count(),
        finish_layer_mm: settings.finish_layer_mm,
        cost_mean: settings.cost_mean as u32,
        _pad1: 0,
        _pad2: 0,
        cap_depth_factor: {
            let r = &settings.robust;
            let worst = |sd: f32| 1.0 + 2.0 * r.inflation * sd;
            if r.sample_count() > 1 {
                worst(r.a_sd_rel) * worst(r.energy_sd_rel)
            } else {
                1.0
            }
        },
    };
    let slopes = if model.incidence != 0 {
        kernels::surface_slopes(&params.grid, root)
    } else {
        Vec::new()
    };
    TreeInputs {
        params,
        slopes,
        target: target.to_vec(),
        constraint: kernels::kernel_constraint(constraint),
        roi: roi.to_vec(),
        root: root.to_vec(),
        root_node: Node {
            shot: KernelShot {
                aim: [0.0; 3],
                energy_j: 0.0,
                dir: [0.0, 0.0, -1.0],
                r_max2: 0.0,
            },
            parent: u32::MAX,
            depth: 0,
            sum_sq: root_sum,
            z_lo: root_lo,
            tilt_x_rad: 0.0,
            tilt_y_rad: 0.0,
            _pad0: 0,
            _pad1: 0,
        },
        material,
        tilts: pairs,
        dirs,
        energies,
        probes,
        robust,
    }
}

/// The planner settings a tree needs.
#[derive(Clone, Copy, Debug)]
pub struct TreeSettings {
    /// Node capacity.
    pub nodes: usize,
    /// Parent draws per round (at most 64).
    pub parents: usize,
    /// Candidates per draw.
    pub per_draw: usize,
    /// Evaluations allowed.
    pub max_evals: u64,
    /// Seed.
    pub seed: u64,
    /// Overcut weight.
    pub lambda: f32,
    /// Node-weight exponent.
    pub node_weight_power: f64,
    /// Normalise weights to the cost range.
    pub normalize: bool,
    /// Energy spread (J).
    pub spread_j: f32,
    /// Uniform energy fraction.
    pub uniform_frac: f32,
    /// The perturbation samples of robust evaluation.
    pub robust: crate::model::kernels::Robustness,
    /// Finishing layer (mm).
    pub finish_layer_mm: f32,
    /// A candidate's cost change is the mean over its samples (`false`: the nominal
    /// sample's).
    pub cost_mean: bool,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::combine_samples;
    use std::cell::RefCell;

    fn ev(k: usize, feasible: bool) -> Eval {
        Eval {
            delta_sum_sq: -(k as f32) - 1.0,
            z_min_mm: -0.1 * k as f32,
            feasible: feasible as u32,
            _pad: 0,
        }
    }

    #[test]
    fn samples_stop_at_the_first_infeasible_one_and_keep_the_verdict() {
        for n in [1usize, 2, 5, 16] {
            for bad in (0..n).map(Some).chain([None]) {
                for hot0 in [0usize, n / 2, n - 1, n + 3] {
                    let calls = RefCell::new(Vec::new());
                    let mut out = vec![Eval::NO_CUT; n];
                    let mut hot = hot0;
                    evaluate_samples(&mut out, &mut hot, |k| {
                        calls.borrow_mut().push(k);
                        Some(ev(k, Some(k) != bad))
                    });
                    let calls = calls.into_inner();
                    let full: Vec<Eval> = (0..n).map(|k| ev(k, Some(k) != bad)).collect();
                    let (a, b) = (combine_samples(&out, true), combine_samples(&full, true));
                    assert_eq!(a.feasible, b.feasible, "n {n} bad {bad:?} hot {hot0}");
                    let mut seen = calls.clone();
                    seen.sort_unstable();
                    seen.dedup();
                    assert_eq!(seen.len(), calls.len(), "a sample ran twice: {calls:?}");
                    assert_eq!(calls[0], if hot0 < n { hot0 } else { 0 });
                    match bad {
                        None => {
                            // Every sample ran, each in its own slot: the same bits.
                            assert_eq!(calls.len(), n);
                            assert_eq!(a.delta_sum_sq.to_bits(), b.delta_sum_sq.to_bits());
                            assert_eq!(a.z_min_mm.to_bits(), b.z_min_mm.to_bits());
                            assert_eq!(hot, hot0);
                        }
                        Some(k) => {
                            assert_eq!(*calls.last().unwrap(), k, "stopped after the infeasible one");
                            assert_eq!(hot, k);
                            assert!(out.iter().all(|e| e.feasible == 0));
                        }
                    }
                }
            }
        }
    }

    /// A 0.1 mm grid of `nx × ny` cells whose cell (0, 0) is at `origin` (mm).
    fn grid(nx: u32, ny: u32, origin: [f32; 2]) -> GridInfo {
        GridInfo {
            nx,
            ny,
            spacing_mm: 0.1,
            origin_x_mm: origin[0],
            origin_y_mm: origin[1],
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        }
    }

    #[test]
    fn the_constrained_cell_table_answers_like_a_scan_of_the_rectangle() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let g = grid(23, 17, [0.0, 0.0]);
        for density in [0.0, 0.01, 0.2] {
            let c: Vec<f32> = (0..23 * 17)
                .map(|_| {
                    if rng.random::<f64>() < density {
                        -1.0
                    } else {
                        kernels::NO_CONSTRAINT_MM
                    }
                })
                .collect();
            let t = ConstrainedCells::new(&g, &c);
            for _ in 0..2000 {
                let (y0, y1) = (rng.random_range(0..17u32), rng.random_range(0..17u32));
                let (x0, x1) = (rng.random_range(0..23u32), rng.random_range(0..23u32));
                let scan = (y0..=y1).any(|y| (x0..=x1).any(|x| c[(y * 23 + x) as usize] > kernels::NO_CONSTRAINT_MM));
                assert_eq!(
                    t.any_in((y0, y1), (x0, x1)),
                    scan,
                    "rows {y0}..={y1} columns {x0}..={x1}"
                );
            }
        }
    }

    #[test]
    fn a_footprints_columns_hold_every_rows_range() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let g = grid(60, 50, [-3.0, -2.5]);
        let mut checked = 0;
        for _ in 0..3000 {
            let (tx, ty) = (rng.random_range(-0.17f32..0.17), rng.random_range(-0.17f32..0.17));
            let n = (tx * tx + ty * ty + 1.0).sqrt();
            let s = KernelShot {
                aim: [
                    rng.random_range(-4.0..4.0),
                    rng.random_range(-3.5..3.5),
                    rng.random_range(-1.0..0.0),
                ],
                energy_j: 3.0,
                dir: [tx / n, ty / n, -1.0 / n],
                r_max2: rng.random_range(0.0f32..1.0),
            };
            let Some(fp) = Footprint::new(&g, &s, -2.0, 0.5) else {
                continue;
            };
            let (x0, x1) = fp.columns(&g);
            let (y0, y1) = (fp.iy0, fp.iy1);
            for iy in y0..=y1 {
                let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
                if let Some((a, b)) = fp.row(&g, y) {
                    assert!(x0 <= a && b <= x1, "row {iy}: {a}..={b} outside {x0}..={x1}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 10_000, "only {checked} rows checked");
    }
}
