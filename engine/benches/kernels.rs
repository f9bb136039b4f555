//! Criterion benches of the CPU kernel twins and one planner tree.
//! `cargo bench -p rats-engine --bench kernels`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rand::Rng;
use rats_engine::kernels::{apply_shot, evaluate_shot, GridInfo, KShot, Model};
use rats_engine::planner::{Candidate, CpuEvaluator, Evaluator, ParentView, Planner, Problem};
use rats_engine::rng::rng_for;
use rats_engine::scenario::Scenario;

fn bench(c: &mut Criterion) {
    let sc = Scenario::builtin("square_well").unwrap().unwrap();
    let scene = sc.build_scene(1).unwrap();
    let lti = sc.laser().lti;
    let g = GridInfo::from(scene.grid());
    let m = Model::from(&lti);
    let mut rng = rng_for(1, "bench", 0);
    // A partly cut parent so footprints see relief.
    let mut parent = scene.z0.z_mm.clone();
    for _ in 0..30 {
        let s = KShot::new(
            &lti,
            [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), 0.0],
            [0.0, 0.0],
            3.5,
        );
        apply_shot(&g, &m, &mut parent, &s, -2.0, 0.0);
    }
    let shots: Vec<KShot> = (0..65_536)
        .map(|_| {
            let (x, y) = (rng.random_range(-3.0f32..3.0), rng.random_range(-3.0f32..3.0));
            let z = rats_engine::heightfield::bilinear(scene.grid(), &parent, x, y);
            KShot::new(
                &lti,
                [x, y, z],
                [rng.random_range(-0.17..0.17), rng.random_range(-0.17..0.17)],
                rng.random_range(2.0..3.6),
            )
        })
        .collect();
    let mut group = c.benchmark_group("evaluate_shot");
    group.throughput(Throughput::Elements(1));
    group.bench_function("single", |b| {
        let mut k = 0;
        b.iter(|| {
            k = (k + 1) % shots.len();
            evaluate_shot(
                &g,
                &m,
                &parent,
                &scene.target,
                &scene.constraint,
                &scene.roi,
                &shots[k],
                -2.0,
                0.0,
                2.0,
            )
        })
    });
    group.finish();
    let problem = Problem {
        grid: g,
        model: m,
        target: &scene.target,
        constraint: &scene.constraint,
        roi: &scene.roi,
        lambda: 2.0,
        z_hi: 0.0,
    };
    let views = [ParentView { z: &parent, z_lo: -2.0 }];
    let mut group = c.benchmark_group("cpu_batch");
    for n in [1024usize, 4096, 16_384, 65_536] {
        let cands: Vec<Candidate> = shots[..n].iter().map(|&shot| Candidate { slot: 0, shot }).collect();
        group.throughput(Throughput::Elements(n as u64));
        group.bench_with_input(BenchmarkId::from_parameter(n), &cands, |b, cands| {
            b.iter(|| CpuEvaluator.evaluate(&problem, &views, cands))
        });
    }
    group.finish();
    // The same batches on the GPU backend, when an adapter exists (lavapipe counts: its
    // figures are correctness evidence, not GPU performance).
    match rats_engine::gpu::GpuEvaluator::new(rats_engine::gpu::AdapterKind::Any) {
        Ok(gpu) => {
            eprintln!("gpu_batch on {}", gpu.adapter());
            let mut group = c.benchmark_group("gpu_batch");
            for n in [1024usize, 4096, 16_384, 65_536] {
                let cands: Vec<Candidate> = shots[..n].iter().map(|&shot| Candidate { slot: 0, shot }).collect();
                group.throughput(Throughput::Elements(n as u64));
                group.bench_with_input(BenchmarkId::from_parameter(n), &cands, |b, cands| {
                    b.iter(|| gpu.evaluate(&problem, &views, cands))
                });
            }
            group.finish();
        }
        Err(e) => eprintln!("gpu_batch skipped: {e}"),
    }
    let planner_params = sc.file.planner.clone();
    let planner = Planner::new(&scene, sc.laser().lti_capped(), &planner_params, &CpuEvaluator);
    let mut group = c.benchmark_group("tree");
    group.sample_size(20);
    group.throughput(Throughput::Elements(10_000));
    group.bench_function("square_well_10k_nodes", |b| {
        let mut seed = 0;
        b.iter(|| {
            seed += 1;
            planner.plan_tree(&scene.z0, 10_000, seed)
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
