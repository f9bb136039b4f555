//! Criterion benches of the CPU kernel twins (`evaluate_shot`, `apply_shot`), one tree
//! round and a whole planner tree, on the problem of `rats bench`
//! ([`rats_engine::study::bench::BatchBench`]), and one constrained robust tree on the scenes with
//! a structure ([`rats_engine::study::bench::RobustTreeBench`]). Results and ratios: README, "Performance".
//! `cargo bench -p rats-engine --bench kernels`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rats_engine::model::kernels::{apply_shot, evaluate_shot, Robustness};
use rats_engine::plan::tree::{grow_tree_cpu_from, initial_state};
use rats_engine::plan::{CpuEvaluator, Evaluator, Planner};
use rats_engine::study::bench::{BatchBench, RobustTreeBench};

fn bench(c: &mut Criterion) {
    let b = BatchBench::new().expect("the embedded square_well builds");
    let all = b.candidates(65_536, 1);
    let scene = &b.scene;
    let mut group = c.benchmark_group("evaluate_shot");
    group.throughput(Throughput::Elements(1));
    group.bench_function("single", |bch| {
        let mut k = 0;
        bch.iter(|| {
            k = (k + 1) % all.len();
            evaluate_shot(
                &b.grid,
                &b.model,
                &b.parent,
                &scene.target,
                &scene.constraint,
                &scene.roi,
                &all[k].shot,
                b.parent_lo,
                0.0,
                2.0,
            )
        })
    });
    group.finish();
    let mut group = c.benchmark_group("apply_shot");
    group.throughput(Throughput::Elements(1));
    group.bench_function("single", |bch| {
        let mut z = b.parent.clone();
        let mut k = 0;
        bch.iter(|| {
            k = (k + 1) % all.len();
            // Every 4096 shots, start again from the bench's parent (a surface cut ever
            // deeper would drift from the problem measured).
            if k % 4096 == 0 {
                z.copy_from_slice(&b.parent);
            }
            apply_shot(&b.grid, &b.model, &mut z, &all[k].shot, -4.0, 0.0)
        })
    });
    group.finish();
    let problem = b.problem(2.0, Robustness::nominal());
    let robust = b.problem(2.0, b.default_robustness(16));
    let views = b.parents();
    let mut group = c.benchmark_group("cpu_batch");
    for n in [1024usize, 4096, 16_384, 65_536] {
        group.throughput(Throughput::Elements(n as u64));
        group.bench_with_input(BenchmarkId::from_parameter(n), &all[..n], |bch, cands| {
            bch.iter(|| CpuEvaluator.evaluate(&problem, &views, cands))
        });
    }
    group.finish();
    let mut group = c.benchmark_group("cpu_batch_robust_16_samples");
    for n in [1024usize, 4096] {
        group.throughput(Throughput::Elements(16 * n as u64));
        group.bench_with_input(BenchmarkId::from_parameter(n), &all[..n], |bch, cands| {
            bch.iter(|| CpuEvaluator.evaluate(&robust, &views, cands))
        });
    }
    group.finish();
    // The same batches on the GPU backend, when an adapter exists (lavapipe counts: its
    // figures are correctness evidence, not GPU performance).
    match rats_engine::plan::gpu::GpuEvaluator::new(rats_engine::plan::gpu::AdapterKind::Any) {
        Ok(gpu) => {
            eprintln!("gpu_batch on {}", gpu.adapter());
            let mut group = c.benchmark_group("gpu_batch");
            for n in [1024usize, 4096, 16_384, 65_536] {
                group.throughput(Throughput::Elements(n as u64));
                group.bench_with_input(BenchmarkId::from_parameter(n), &all[..n], |bch, cands| {
                    bch.iter(|| gpu.evaluate(&problem, &views, cands))
                });
            }
            group.finish();
        }
        Err(e) => eprintln!("gpu_batch skipped: {e}"),
    }
    let sc = &b.scenario;
    let planner = Planner::new(scene, &sc.laser(), &sc.file.planner, &CpuEvaluator);
    // One round (512 candidates, 16 parents) of a tree grown to 5 000 nodes: parents drawn,
    // materialised from the root (a fresh round has no surface cache), sampled, evaluated,
    // accepted.
    let inp = planner.tree_inputs(&scene.z0, 10_000, 7);
    let (half, half_nodes) = {
        let root = vec![inp.root_node];
        let (mut out, mut nodes) = grow_tree_cpu_from(&inp, root, initial_state(&inp.root_node), 1);
        while (out.state.n_nodes as usize) < 5_000 && out.state.done == 0 {
            (out, nodes) = grow_tree_cpu_from(&inp, nodes, out.state, 1);
        }
        (out.state, nodes)
    };
    let mut group = c.benchmark_group("tree_round");
    group.throughput(Throughput::Elements(
        inp.params.parents as u64 * inp.params.per_draw as u64,
    ));
    group.bench_function("square_well_at_5k_nodes", |bch| {
        bch.iter(|| grow_tree_cpu_from(&inp, half_nodes.clone(), half, 1))
    });
    group.finish();
    let mut group = c.benchmark_group("tree");
    group.sample_size(20);
    group.throughput(Throughput::Elements(10_000));
    group.bench_function("square_well_10k_nodes", |bch| {
        let mut seed = 0;
        bch.iter(|| {
            seed += 1;
            planner.plan_tree(&scene.z0, 10_000, seed)
        })
    });
    group.finish();
    // One constrained robust tree: the first tree of a feedback run of each scene with a
    // structure, its scenario's node count and K robust samples (what a surgeon waits for
    // near a vessel).
    let mut group = c.benchmark_group("tree_constrained_robust");
    group.sample_size(10);
    for name in ["subsurface_sphere", "scenarios/vessel_mesh.toml"] {
        let path = format!("{}/../{name}", env!("CARGO_MANIFEST_DIR"));
        let b = RobustTreeBench::new(if name.ends_with(".toml") { &path } else { name })
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let planner = b.planner(&CpuEvaluator);
        let nodes = b.scenario.file.planner.nodes;
        let id = format!("{}_{}k_nodes_k{}", b.scenario.file.name, nodes / 1000, b.robust.samples);
        group.bench_function(id, |bch| {
            let mut seed = 0;
            bch.iter(|| {
                seed += 1;
                planner.plan_tree(&b.scene.z0, nodes, seed)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
