//! Which evaluator the planner runs its kernels on — `auto`, `cpu` or `gpu` — decided in
//! one place for the CLI's `--backend` and the Python package's `backend=`.

use crate::plan::gpu::{AdapterKind, GpuError, GpuEvaluator};
use crate::plan::{CpuEvaluator, Evaluator};

/// A backend as a user names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendChoice {
    /// A hardware GPU if there is one, else the CPU (a software GPU is not faster).
    Auto,
    /// The CPU twins of the kernels, in parallel with rayon.
    Cpu,
    /// The WGSL kernels through wgpu, on any adapter whose limits hold them (software
    /// ones included).
    Gpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(BackendChoice::Auto),
            "cpu" => Ok(BackendChoice::Cpu),
            "gpu" => Ok(BackendChoice::Gpu),
            _ => Err(format!("backend `{s}`: expected auto, cpu or gpu")),
        }
    }
}

/// The chosen evaluation backend and a description of where it runs.
pub struct Backend {
    /// The evaluator.
    pub evaluator: Box<dyn Evaluator + Send>,
    /// Where it runs, e.g. `cpu (2 threads)` or the GPU adapter's name.
    pub adapter: String,
}

impl Backend {
    /// Opens the backend. `Auto` never fails: without a hardware GPU it is the CPU.
    pub fn open(choice: BackendChoice) -> Result<Self, GpuError> {
        let cpu = || Backend {
            evaluator: Box::new(CpuEvaluator),
            adapter: format!("cpu ({} threads)", rayon::current_num_threads()),
        };
        let gpu = |g: GpuEvaluator| Backend {
            adapter: g.adapter().to_string(),
            evaluator: Box::new(g),
        };
        Ok(match choice {
            BackendChoice::Cpu => cpu(),
            BackendChoice::Gpu => gpu(GpuEvaluator::new(AdapterKind::Any)?),
            BackendChoice::Auto => GpuEvaluator::new(AdapterKind::Hardware)
                .map(gpu)
                .unwrap_or_else(|_| cpu()),
        })
    }

    /// The evaluator.
    pub fn evaluator(&self) -> &dyn Evaluator {
        self.evaluator.as_ref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_a_wrong_one_lists_the_choices() {
        assert_eq!("cpu".parse(), Ok(BackendChoice::Cpu));
        assert_eq!("auto".parse(), Ok(BackendChoice::Auto));
        assert_eq!("gpu".parse(), Ok(BackendChoice::Gpu));
        let e = "cuda".parse::<BackendChoice>().unwrap_err();
        assert!(e.contains("cuda") && e.contains("auto, cpu or gpu"), "{e}");
        let b = Backend::open(BackendChoice::Cpu).unwrap();
        assert_eq!(b.evaluator().name(), "cpu");
        assert!(b.adapter.starts_with("cpu ("), "{}", b.adapter);
    }
}
