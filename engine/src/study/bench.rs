//! The benchmark problems of `rats bench` and the criterion benches
//! (`engine/benches/kernels.rs`), built in one place so both measure the same thing.
//!
//! The batch problem is the embedded `square_well` with a partly cut parent surface (30
//! seeded craters, so footprints see relief) and seeded candidates aimed inside the well
//! with tilts up to ±0.17 rad and energies of 2–3.6 J.

use crate::error::{EngineError, Result};
use crate::model::kernels::{self, Candidate, GridInfo, KernelShot, Model, Robustness};
use crate::model::scene::Scene;
use crate::plan::{ParentView, Problem};
use crate::rng::rng_for;
use crate::scenario::Scenario;
use rand::Rng as _;

/// The batch benchmark's inputs.
pub struct BatchBench {
    /// The scenario (embedded `square_well`).
    pub scenario: Scenario,
    /// Its scene (seed 1).
    pub scene: Scene,
    /// The grid in kernel form.
    pub grid: GridInfo,
    /// The crater model in kernel form.
    pub model: Model,
    /// The parent surface every candidate is evaluated on.
    pub parent: Vec<f32>,
    /// Lower bound of `parent`.
    pub parent_lo: f32,
    /// `parent`'s slopes, which the incidence loss reads where `model` has it.
    pub slopes: Vec<[f32; 4]>,
}

impl BatchBench {
    /// Builds the problem.
    pub fn new() -> Result<Self> {
        let scenario = Scenario::builtin("square_well").unwrap_or_else(|| {
            Err(EngineError::UnknownScenario {
                name: "square_well".into(),
                builtins: String::new(),
            })
        })?;
        let scene = scenario.build_scene(1)?;
        let lti = scenario.laser().lti;
        let grid = GridInfo::from(scene.grid());
        let model = Model::from(&lti);
        let mut rng = rng_for(1, "bench", 0);
        let mut parent = scene.z0.z_mm.clone();
        for _ in 0..30 {
            let s = KernelShot::new(
                &lti,
                [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), 0.0],
                [0.0, 0.0],
                3.5,
            );
            kernels::apply_shot(&grid, &model, &mut parent, &[], &s, -2.0, 0.0);
        }
        Ok(BatchBench {
            scenario,
            scene,
            grid,
            model,
            slopes: kernels::surface_slopes(&grid, &parent),
            parent,
            parent_lo: -2.0,
        })
    }

    /// `n` seeded candidates on parent slot 0.
    pub fn candidates(&self, n: usize, seed: u64) -> Vec<Candidate> {
        let lti = self.scenario.laser().lti;
        let mut rng = rng_for(seed, "bench-candidates", 0);
        (0..n)
            .map(|_| {
                let (x, y) = (rng.random_range(-3.0f32..3.0), rng.random_range(-3.0f32..3.0));
                let z = crate::model::heightfield::bilinear(self.scene.grid(), &self.parent, x, y);
                let tilt = [rng.random_range(-0.17..0.17), rng.random_range(-0.17..0.17)];
                let shot = KernelShot::new(&lti, [x, y, z], tilt, rng.random_range(2.0..3.6));
                Candidate::new(0, shot, tilt, rng.random())
            })
            .collect()
    }

    /// The batch problem with overcut weight `lambda`, each candidate evaluated under the
    /// perturbation samples of `robust`.
    pub fn problem(&self, lambda: f32, robust: Robustness) -> Problem<'_> {
        Problem {
            grid: self.grid,
            model: self.model,
            target: &self.scene.target,
            constraint: &self.scene.constraint,
            roi: &self.scene.roi,
            lambda,
            z_hi: 0.0,
            robust,
            slopes: &self.slopes,
        }
    }

    /// The robust spread of the default rig model before any estimate, with `samples`
    /// samples per candidate (the benchmark of robust evaluation).
    pub fn default_robustness(&self, samples: u32) -> Robustness {
        let rig = crate::model::rig_model::RigModel::default();
        let est = crate::plan::uncertainty::RigEstimate::prior(&rig);
        Robustness {
            samples,
            inflation: 1.7,
            ..crate::plan::uncertainty::robustness(&rig, &self.scenario.laser(), &est)
        }
    }

    /// The one parent surface.
    pub fn parents(&self) -> [ParentView<'_>; 1] {
        [ParentView {
            z: &self.parent,
            z_lo: self.parent_lo,
        }]
    }
}

/// The first tree of a feedback run on a scene with a structure, as the loop plans it: the
/// planning constraint (the scene's), the model laser and the robust samples of
/// [`crate::closed_loop::config::LoopConfig::knowledge`] before any rescan (the default
/// rig model, uncalibrated: K samples, the energy spread by the uncalibrated bound).
pub struct RobustTreeBench {
    /// The scenario.
    pub scenario: Scenario,
    /// Its scene (seed 1).
    pub scene: Scene,
    /// The laser as the planner models it.
    pub laser: crate::model::lti::Laser,
    /// The robust samples.
    pub robust: Robustness,
}

impl RobustTreeBench {
    /// The problem of scenario `name` (a file or a built-in name).
    pub fn new(name: &str) -> Result<Self> {
        use crate::closed_loop::{config::LoopConfig, RunOptions};
        let scenario = Scenario::resolve(name)?;
        let scene = scenario.build_scene(1)?;
        let opts = RunOptions::simulation(crate::scenario::Mode::Feedback, false, 1);
        let cfg = LoopConfig::new(&scenario, *scene.grid(), opts);
        let cal = crate::closed_loop::selfcal::SelfCal::new(&cfg.rig);
        let (_, laser, robust) = cfg.knowledge(&cal);
        Ok(RobustTreeBench {
            scenario,
            scene,
            laser,
            robust,
        })
    }

    /// The planner of the first tree on `evaluator`.
    pub fn planner<'a>(&'a self, evaluator: &'a dyn crate::plan::Evaluator) -> crate::plan::Planner<'a> {
        crate::plan::Planner::new(&self.scene, &self.laser, &self.scenario.file.planner, evaluator)
            .with_robustness(self.robust)
    }
}

/// Peak resident memory of this process (MiB), from `/proc/self/status` (NaN elsewhere).
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kib| kib / 1024.0)
        .unwrap_or(f64::NAN)
}

/// The CPU's model as the OS names it (`/proc/cpuinfo`'s `model name`, with family and
/// model numbers, which tell apart CPUs a hypervisor names alike), else the architecture.
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |k: &str| {
        info.lines()
            .find(|l| l.split(':').next().map(str::trim) == Some(k))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    match field("model name") {
        Some(name) => match (field("cpu family"), field("model")) {
            (Some(f), Some(m)) => format!("{name} (family {f}, model {m})"),
            _ => name,
        },
        None => std::env::consts::ARCH.to_string(),
    }
}

/// Smallest, quartiles and largest of `v` (for the spread of repeated timings); NaNs for
/// an empty `v`.
pub fn spread(v: &[f64]) -> serde_json::Value {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |f: f64| {
        s.get(((s.len().max(1) - 1) as f64 * f).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    serde_json::json!({"min": q(0.0), "q1": q(0.25), "median": q(0.5), "q3": q(0.75), "max": q(1.0), "n": s.len()})
}

/// The median of `v` (sorted in place); NaN when empty.
pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
