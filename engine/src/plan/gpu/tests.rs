//! Parity of every kernel with its CPU twin, the fallback, and planner parity. Set
//! `RATS_REQUIRE_GPU=1` (CI does) to make a missing adapter a failure; without it the
//! tests report themselves skipped.

mod kernels {
    use super::context;
    use crate::model::heightfield::Grid;
    use crate::model::kernels::{self, apply_shot, Candidate, GridInfo, KernelShot, Model, Robustness};
    use crate::model::lti::LtiParams;
    use crate::model::scene;
    use crate::plan::gpu::GpuEvaluator;
    use crate::plan::{CpuEvaluator, Evaluator, ParentView, Problem};
    use crate::rng::rng_for;
    use rand::Rng as _;

    struct Case {
        grid: Grid,
        parents: Vec<Vec<f32>>,
        lo: Vec<f32>,
        target: Vec<f32>,
        constraint: Vec<f32>,
        roi: Vec<f32>,
        cands: Vec<Candidate>,
        /// The first parent's slopes (the tree root's, in a tree).
        slopes: Vec<[f32; 4]>,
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
                let s = KernelShot::new(
                    &lti,
                    [rng.random_range(x0..x1), rng.random_range(y0..y1), 0.0],
                    [rng.random_range(-0.17..0.17), rng.random_range(-0.17..0.17)],
                    rng.random_range(2.0..9.0),
                );
                apply_shot(&g, &m, &mut z, &[], &s, -10.0, 1.0);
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
                let z = crate::model::heightfield::bilinear(&grid, &parents[slot as usize], aim[0], aim[1]);
                let tilt = [rng.random_range(-0.1745..0.1745), rng.random_range(-0.1745..0.1745)];
                Candidate::new(
                    slot,
                    KernelShot::new(&lti, [aim[0], aim[1], z], tilt, rng.random_range(1.5..11.05)),
                    tilt,
                    rng.random(),
                )
            })
            .collect();
        Case {
            slopes: kernels::surface_slopes(&g, &parents[0]),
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
        robust_problem(c, Robustness::nominal())
    }

    fn robust_problem(c: &Case, robust: Robustness) -> Problem<'_> {
        Problem {
            grid: GridInfo::from(&c.grid),
            model: Model::from(&LtiParams::default()),
            target: &c.target,
            constraint: &c.constraint,
            roi: &c.roi,
            lambda: 2.0,
            z_hi: 1.0,
            robust,
            slopes: &c.slopes,
        }
    }

    /// The default rig model's spread before any estimate, `samples` per candidate.
    pub(super) fn default_spread(samples: u32) -> Robustness {
        let plant = crate::model::rig_model::RigModel::default();
        let laser = crate::model::lti::Laser {
            lti: LtiParams::default(),
            exposure_s: 1.5,
            incidence: false,
        };
        Robustness {
            samples,
            inflation: 1.7,
            ..crate::plan::uncertainty::robustness(
                &plant,
                &laser,
                &crate::plan::uncertainty::RigEstimate::prior(&plant),
            )
        }
    }

    fn views(c: &Case) -> Vec<ParentView<'_>> {
        c.parents
            .iter()
            .zip(&c.lo)
            .map(|(z, &z_lo)| ParentView { z, z_lo })
            .collect()
    }

    /// `evaluate_shot` on both backends, per candidate and perturbation sample: costs within
    /// 1e-4 relative (the cost changes within 1e-3 of their size), lowest heights within
    /// 1e-4 mm, feasibility flags exactly. Cases: the
    /// nominal model (one sample) and the default plant's spread (8 and 16 samples), with
    /// and without the incidence loss and an energy-dependent width.
    #[test]
    fn evaluate_shot_matches_its_cpu_twin() {
        let Some(gpu) = context() else { return };
        for (seed, n, samples, incidence, width_exp) in [
            (1u64, 1usize, 1u32, false, 0.0f32),
            (2, 37, 1, true, 0.0),
            (3, 4096, 1, false, 0.0),
            (7, 4096, 1, true, 0.0),
            (4, 20_000, 1, false, 0.0),
            (5, 2000, 8, true, 0.0),
            (6, 4096, 16, false, 0.0),
            (8, 4096, 1, true, 0.13),
            (9, 2000, 16, false, -0.2),
        ] {
            let c = case(seed, n);
            let mut p = robust_problem(
                &c,
                if samples > 1 {
                    default_spread(samples)
                } else {
                    Robustness::nominal()
                },
            );
            p.model = p.model.with_incidence(incidence);
            // An energy-dependent width (the candidates' radii are the constant width's:
            // both backends cut inside the same footprint).
            p.model.width_exp = width_exp;
            let ns = p.robust.sample_count() as usize;
            assert_eq!(ns, samples as usize);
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
            assert_eq!(cpu.len(), n * ns);
            for (k, (a, b)) in cpu.iter().zip(&dev).enumerate() {
                let base = parent_sums[c.cands[k / ns].slot as usize];
                let (ca, cb) = (base + a.delta_sum_sq as f64, base + b.delta_sum_sq as f64);
                let rel = (ca - cb).abs() / ca.abs().max(1.0);
                worst = worst.max(rel);
                assert!(rel <= 1e-4, "seed {seed} cand {k}: cost {ca} vs {cb}");
                // The change itself is a sum of ~100–300 f32 terms the device may fuse
                // into multiply–adds: within 1e-3 of its size.
                assert!(
                    (a.delta_sum_sq - b.delta_sum_sq).abs() <= 1e-3 * a.delta_sum_sq.abs().max(1.0),
                    "seed {seed} cand {k}: delta {} vs {}",
                    a.delta_sum_sq,
                    b.delta_sum_sq
                );
                assert_eq!(a.cuts(), b.cuts(), "seed {seed} cand {k}");
                if a.cuts() {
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
                    infeasible > n * ns / 50,
                    "seed {seed}: the case must hit the constraint ({infeasible})"
                );
            }
            eprintln!(
                "seed {seed}: {n} candidates × {ns} samples, {infeasible} infeasible, worst cost rel. diff {worst:.2e}"
            );
        }
    }

    #[test]
    fn a_failed_dispatch_falls_back_to_the_cpu_and_says_so() {
        let Some(gpu): Option<GpuEvaluator> = context() else {
            return;
        };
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
        use crate::plan::Planner;
        let Some(gpu) = context() else { return };
        let sc = crate::scenario::test_scenario("[planner]\nnodes = 600\n");
        let scene = sc.build_scene(3).unwrap();
        let planner = Planner::new(&scene, &sc.laser(), &sc.file.planner, &gpu);
        let inp = planner.tree_inputs(&scene.z0, 600, 5);
        gpu.inject_fault("out of memory (test)");
        let e = gpu.try_grow_tree(&inp).unwrap_err().to_string();
        assert!(e.contains("out of memory (test)"), "{e}");
        gpu.inject_fault("device lost (test)");
        let plan = planner.plan_tree(&scene.z0, 600, 5);
        assert!(gpu.fell_back() && gpu.name() == "gpu-fell-back-to-cpu");
        let cpu = Planner::new(&scene, &sc.laser(), &sc.file.planner, &CpuEvaluator).plan_tree(&scene.z0, 600, 5);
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

mod planner_parity {
    //! Planner parity. Each round's kernels agree across backends when they start from the
    //! same tree (tested round by round below). Whole trees agree node for node until the
    //! first near-tie: node costs carry the device's last-bit differences in `sqrt`, in
    //! multiply–adds it fuses and in the samples' `log`/`pow`, so a parent draw whose integer weight lands on the other side of a
    //! quantisation step, or a crater that grazes the constraint, can send the two trees
    //! apart; after that they are two samples of the same search. So the contract is: the
    //! same plan where no near-tie occurs (as on these unconstrained seeds), and otherwise
    //! the same quality — best cost within 10 % of the tree's improvement — and, for whole
    //! runs, the same metrics within the plant's noise (the end-to-end test
    //! `gpu_and_cpu_backends_give_the_same_metrics_within_the_plant_noise`).
    use super::context;
    use crate::plan::{CpuEvaluator, Planner};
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
            // Robust trees, 16 samples of the default plant's prior spread, under either
            // cost: the CPU twins stop a candidate's samples at the first infeasible one
            // and, under the nominal cost, skip those whose footprint holds no
            // constrained cell; the device evaluates samples 0 and 1 of every candidate
            // and the others only where those passed. Counters (rejected ones
            // included) and nodes must still agree. Without a constraint the nominal cost
            // takes one sample, and the mean all 16.
            (sphere, "nodes = 1500\nrobust_cost = \"mean\"\n# robust 16"),
            (sphere, "nodes = 1500\nrobust_cost = \"nominal\"\n# robust 16"),
            // The incidence loss, on the root's slopes, with and without robust samples.
            (
                sphere,
                "nodes = 1500\n# incidence\nrobust_cost = \"nominal\"\n# robust 16",
            ),
            ("", "nodes = 1500\n# incidence"),
            // An energy-dependent crater width (`[laser] width_exp`), robust and sloped.
            (
                "[laser]\nwidth_exp = 0.13\n[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.4, 0.0]\nradius_mm = 1.2\ntop_below_surface_mm = 0.4\n",
                "nodes = 1500\n# incidence\nrobust_cost = \"nominal\"\n# robust 16",
            ),
            ("", "nodes = 1500\nrobust_cost = \"nominal\"\n# robust 1"),
            ("", "nodes = 1000\nrobust_cost = \"mean\"\n# robust 16"),
            // Tiny batches, deep trees.
            ("", "nodes = 300\nbatch = 16\nparents_per_round = 4"),
            // Huge batches: 4096 candidates from 64 parents per round.
            (sphere, "nodes = 9000\nbatch = 4096\nparents_per_round = 64"),
        ];
        let (mut rounds_checked, mut nodes_checked, mut rejected_checked) = (0usize, 0usize, 0usize);
        // A well that reaches the grid's edges: aims, projections and craters at the border.
        let edge = "name = \"edge\"\n[grid]\nsize_mm = [4.0, 3.0]\n[surface]\nkind = \"uneven\"\n\
                    amplitude_mm = 0.05\ncorrelation_mm = 1.0\n[objective]\nkind = \"rect_well\"\n\
                    size_mm = [4.0, 3.0]\ndepth_mm = 1.0\n[planner]\nnodes = 1200\n";
        let scenarios = cases
            .iter()
            .map(|(extra, settings)| (test_scenario(&format!("{extra}[planner]\n{settings}\n")), *settings))
            .chain(std::iter::once((
                crate::scenario::Scenario::from_toml(edge, "edge.toml", ".".into()).unwrap(),
                "edge-to-edge well # incidence",
            )));
        for (sc, settings) in scenarios {
            let scene = sc.build_scene(6).unwrap();
            let params = &sc.file.planner;
            for seed in [1u64, 2] {
                let laser = crate::model::lti::Laser {
                    incidence: settings.contains("# incidence"),
                    ..sc.laser()
                };
                let mut planner = Planner::new(&scene, &laser, params, &CpuEvaluator);
                let robust = settings.contains("# robust");
                if robust {
                    planner = planner.with_robustness(super::kernels::default_spread(16));
                }
                let inp = planner.tree_inputs(&scene.z0, params.nodes, seed);
                let want = if settings.ends_with("# robust 16") { 16 } else { 1 };
                assert_eq!(inp.params.samples, want, "{settings}");
                assert_eq!(inp.robust.sample_count(), want, "{settings}: the spread's count");
                let mut nodes = vec![inp.root_node];
                let mut st = crate::plan::tree::initial_state(&inp.root_node);
                while st.done == 0 {
                    let (cpu, cpu_nodes) = crate::plan::tree::grow_tree_cpu_from(&inp, nodes.clone(), st, 1);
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
                            (x.shot.energy_j, x.tilt_x_rad, x.tilt_y_rad),
                            (y.shot.energy_j, y.tilt_x_rad, y.tilt_y_rad),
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
                if robust {
                    rejected_checked += st.rejected as usize;
                }
                // best_node alone (zero rounds) on the final tree.
                let dev = gpu.try_grow_tree_from(&inp, &nodes, st, Some(0)).expect("best_node");
                let mut cpu_st = st;
                crate::plan::tree::best_node(&nodes, &mut cpu_st);
                assert_eq!(dev.state.best, cpu_st.best, "{settings} seed {seed}: best node");
                assert_eq!(
                    dev.path,
                    crate::plan::tree::path_to(&nodes, cpu_st.best),
                    "{settings} seed {seed}: best path"
                );
            }
        }
        eprintln!("tree parity: {rounds_checked} rounds, {nodes_checked} nodes agree, {rejected_checked} rejected candidates counted alike");
        assert!(
            rejected_checked > 0,
            "no tree rejected a candidate: the feasibility path went untested"
        );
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
                let cpu = Planner::new(&scene, &sc.laser(), params, &CpuEvaluator).plan_tree(&scene.z0, 1500, seed);
                let dev = Planner::new(&scene, &sc.laser(), params, &gpu).plan_tree(&scene.z0, 1500, seed);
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

/// The GPU evaluator, or `None` (reported as skipped) when there is no adapter and
/// `RATS_REQUIRE_GPU` is not `1`.
pub(crate) fn context() -> Option<crate::plan::gpu::GpuEvaluator> {
    match crate::plan::gpu::GpuEvaluator::new(crate::plan::gpu::AdapterKind::Any) {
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
