//! `rats._rats`: the RATS engine as a Python extension module (PyO3). The Python package
//! `rats` (`python/pysrc/rats`) wraps it with keyword overrides and result types.
//!
//! Every function calls the engine code the `rats` CLI calls — `Scenario::resolve_with`,
//! `closed_loop::simulate` and `RunResult::metrics_json`, `Planner::plan_tree`,
//! `fit::fit_table`, `Sweep::execute` and `sweep::summarize` — and releases the GIL
//! (`py.detach`) while the engine works, so a thread pool runs many at once.
//!
//! Errors: a scenario or sweep the engine refuses raises `rats.ScenarioError` (a
//! `ValueError`) with `.field`, `.value` and `.source`; bad arguments raise `ValueError`;
//! anything else the engine reports (a file it cannot write, a GPU that failed) raises
//! `rats.RatsError` (a `RuntimeError`).

mod camera;
mod convert;
mod sweeps;

use convert::{backend_choice, field, grid_dict, mode_of, overrides_of, shots_array, to_py};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyKeyError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use rats_engine::closed_loop::{self, RunOptions};
use rats_engine::model::lti::LtiParams;
use rats_engine::plan::backend::Backend;
use rats_engine::plan::{self as planner, Planner};
use rats_engine::scenario::{Override, Scenario, ScenarioSource};
use rats_engine::{closed_loop::metrics, see::fit, EngineError};
use serde_json::{json, Value};
use std::path::PathBuf;

create_exception!(
    rats,
    RatsError,
    PyRuntimeError,
    "An error the RATS engine reported: a file it cannot read or write, a GPU that failed."
);
create_exception!(
    rats,
    ScenarioError,
    PyValueError,
    "A scenario or sweep the engine refuses. `.source` names the file (or built-in) and its overrides, `.field` the dotted field and `.value` the value where one is to blame (else None)."
);

/// Why an engine call failed, carried out of `py.detach` (which holds no GIL to build a
/// Python exception).
pub(crate) enum Failure {
    Engine(EngineError),
    Other(String),
}

impl From<EngineError> for Failure {
    fn from(e: EngineError) -> Self {
        Failure::Engine(e)
    }
}

impl From<rats_engine::plan::gpu::GpuError> for Failure {
    fn from(e: rats_engine::plan::gpu::GpuError) -> Self {
        Failure::Other(format!("backend: {e}"))
    }
}

pub(crate) fn scenario_error(
    py: Python<'_>,
    message: String,
    source: Option<&str>,
    field: Option<&str>,
    value: Option<&str>,
) -> PyErr {
    let err = ScenarioError::new_err(message);
    let v = err.value(py);
    // Setting plain attributes on a fresh exception instance cannot fail in practice; a
    // failure would only lose the attribute, never the exception.
    let _ = v.setattr("source", source);
    let _ = v.setattr("field", field);
    let _ = v.setattr("value", value);
    err
}

pub(crate) fn engine_err(py: Python<'_>, e: EngineError) -> PyErr {
    let message = e.to_string();
    match &e {
        EngineError::InvalidField { path, field, value, .. } => {
            scenario_error(py, message, Some(path), Some(field), Some(value))
        }
        EngineError::ParseScenario { path, .. } => scenario_error(py, message, Some(path), None, None),
        EngineError::UnknownScenario { name, .. } => scenario_error(py, message, None, None, Some(name)),
        _ => RatsError::new_err(message),
    }
}

pub(crate) fn failure(py: Python<'_>, f: Failure) -> PyErr {
    match f {
        Failure::Engine(e) => engine_err(py, e),
        Failure::Other(m) => RatsError::new_err(m),
    }
}

// ---- scenarios -----------------------------------------------------------------------

/// A validated scenario: a file or built-in with overrides applied.
#[pyclass(name = "Scenario", module = "rats", frozen)]
struct PyScenario {
    inner: Scenario,
    origin: ScenarioSource,
    overrides: Vec<Override>,
}

impl PyScenario {
    fn build(py: Python<'_>, origin: ScenarioSource, overrides: Vec<Override>) -> PyResult<Self> {
        let inner = py.detach(|| origin.build(&overrides)).map_err(|e| engine_err(py, e))?;
        Ok(PyScenario {
            inner,
            origin,
            overrides,
        })
    }
}

fn lookup<'a>(v: &'a Value, dotted: &str) -> Option<&'a Value> {
    dotted.split('.').try_fold(v, |v, k| v.get(k))
}

#[pymethods]
impl PyScenario {
    /// The scenario's `name`.
    #[getter]
    fn name(&self) -> &str {
        &self.inner.file.name
    }

    /// Where it came from, with its overrides (`<embedded square_well> with planner.nodes = 4000`).
    #[getter]
    fn source(&self) -> &str {
        &self.inner.source
    }

    /// The overrides applied, as `{dotted field: value}`.
    #[getter]
    fn overrides<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in &self.overrides {
            d.set_item(k, to_py(py, &serde_json::to_value(v).unwrap_or(Value::Null))?)?;
        }
        Ok(d)
    }

    /// Every field of the validated scenario (defaults filled in) as nested dicts.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let v = serde_json::to_value(&self.inner.file).map_err(|e| RatsError::new_err(e.to_string()))?;
        to_py(py, &v)
    }

    /// The value of one dotted field, e.g. `get("planner.nodes")`; `KeyError` if none.
    fn get<'py>(&self, py: Python<'py>, field: &str) -> PyResult<Bound<'py, PyAny>> {
        let v = serde_json::to_value(&self.inner.file).map_err(|e| RatsError::new_err(e.to_string()))?;
        match lookup(&v, field) {
            Some(x) => to_py(py, x),
            None => Err(PyKeyError::new_err(format!(
                "scenario {}: no field `{field}`",
                self.inner.source
            ))),
        }
    }

    /// The same source with more overrides (later ones win).
    #[pyo3(signature = (overrides))]
    fn with_overrides(&self, py: Python<'_>, overrides: &Bound<'_, PyDict>) -> PyResult<Self> {
        let mut all = self.overrides.clone();
        all.extend(overrides_of(py, Some(overrides))?);
        PyScenario::build(py, self.origin.clone(), all)
    }

    fn __repr__(&self) -> String {
        format!(
            "rats.Scenario({:?}, source={:?})",
            self.inner.file.name, self.inner.source
        )
    }

    /// Pickling (process pools): the source text, its name and folder, and the overrides
    /// as TOML, rebuilt and validated again on the other side.
    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let restore = py.import("rats")?.getattr("_restore_scenario")?;
        let pairs: Vec<toml::Value> = self
            .overrides
            .iter()
            .map(|(k, v)| toml::Value::Array(vec![toml::Value::String(k.clone()), v.clone()]))
            .collect();
        let mut t = toml::Table::new();
        t.insert("overrides".into(), toml::Value::Array(pairs));
        let overrides = toml::to_string(&t).map_err(|e| RatsError::new_err(e.to_string()))?;
        let args = (
            self.origin.text.clone(),
            self.origin.source.clone(),
            self.origin.base_dir.display().to_string(),
            overrides,
        );
        Ok((restore, args.into_pyobject(py)?))
    }
}

/// Rebuilds a pickled [`PyScenario`].
#[pyfunction]
fn _scenario_from_parts(
    py: Python<'_>,
    text: String,
    source: String,
    base_dir: String,
    overrides: &str,
) -> PyResult<PyScenario> {
    let t: toml::Table = toml::from_str(overrides).map_err(|e| RatsError::new_err(e.to_string()))?;
    let pairs = t
        .get("overrides")
        .and_then(|o| o.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|p| match p.as_array().map(Vec::as_slice) {
                    Some([toml::Value::String(k), v]) => Some((k.clone(), v.clone())),
                    _ => None,
                })
                .collect()
        })
        .unwrap_or_default();
    let origin = ScenarioSource {
        text,
        source,
        base_dir: PathBuf::from(base_dir),
    };
    PyScenario::build(py, origin, pairs)
}

/// Loads a scenario: a TOML file, or a built-in by name, with dotted-field overrides
/// (`{"planner.nodes": 4000}`) applied before validation.
#[pyfunction]
#[pyo3(signature = (name_or_path, overrides=None))]
fn load_scenario(py: Python<'_>, name_or_path: &str, overrides: Option<&Bound<'_, PyDict>>) -> PyResult<PyScenario> {
    let overrides = overrides_of(py, overrides)?;
    let origin = ScenarioSource::resolve(name_or_path).map_err(|e| engine_err(py, e))?;
    PyScenario::build(py, origin, overrides)
}

/// The built-in scenarios' names.
#[pyfunction]
fn builtin_scenarios() -> Vec<&'static str> {
    rats_engine::scenario::BUILTIN.iter().map(|(n, _)| *n).collect()
}

/// The scenario an argument names: a `Scenario`, or a name or path.
fn scenario_arg(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Scenario> {
    if let Ok(s) = obj.cast::<PyScenario>() {
        return Ok(s.get().inner.clone());
    }
    let name: String = obj
        .extract()
        .map_err(|_| PyValueError::new_err("scenario: a rats.Scenario, or a built-in name or a TOML path (str)"))?;
    py.detach(|| Scenario::resolve(&name)).map_err(|e| engine_err(py, e))
}

// ---- runs, plans, fits ---------------------------------------------------------------

/// One closed-loop resection against the simulated plant, as `rats run` runs it.
#[pyfunction]
#[pyo3(signature = (scenario, seed=1, mode=None, ideal=false, backend="auto"))]
fn run<'py>(
    py: Python<'py>,
    scenario: &Bound<'py, PyAny>,
    seed: u64,
    mode: Option<&str>,
    ideal: bool,
    backend: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let sc = scenario_arg(py, scenario)?;
    let mode = mode_of(mode)?;
    let choice = backend_choice(backend)?;
    let (m, r, scene) = py
        .detach(|| -> Result<_, Failure> {
            let b = Backend::open(choice)?;
            let scene = sc.build_scene(seed)?;
            let mode = mode.unwrap_or(sc.file.run.mode);
            let opts = RunOptions::simulation(mode, ideal, seed);
            let r = closed_loop::simulate(&sc, &scene, opts, b.evaluator(), &mut |_| {})?;
            let mut m = r.metrics_json(&sc.file.name, mode, seed, ideal, b.evaluator().name(), scene.grid());
            m["adapter"] = json!(b.adapter);
            Ok((m, r, scene))
        })
        .map_err(|f| failure(py, f))?;
    let g = scene.grid();
    let out = PyDict::new(py);
    out.set_item("metrics", to_py(py, &m)?)?;
    out.set_item("grid", grid_dict(py, g)?)?;
    let surfaces = PyDict::new(py);
    surfaces.set_item("initial", field(py, g, &scene.z0.z_mm)?)?;
    surfaces.set_item("objective", field(py, g, &scene.target)?)?;
    surfaces.set_item("constraint", field(py, g, &scene.constraint)?)?;
    surfaces.set_item("plan_constraint", field(py, g, r.plan_constraint())?)?;
    surfaces.set_item("predicted", field(py, g, &r.belief.z_mm)?)?;
    match &r.final_surface {
        Some(f) => surfaces.set_item("final", field(py, g, &f.z_mm)?)?,
        None => surfaces.set_item("final", py.None())?,
    }
    out.set_item("surfaces", surfaces)?;
    out.set_item("shots", shots_array(py, &r.shots, &sc.laser())?)?;
    let h = &r.history;
    let progress = PyDict::new(py);
    let col = |f: &dyn Fn(&closed_loop::HistoryRow) -> f64| h.iter().map(f).collect::<Vec<f64>>();
    progress.set_item(
        "shot",
        PyArray1::from_vec(py, h.iter().map(|r| r.shot as u64).collect()),
    )?;
    progress.set_item(
        "removed_volume_mm3",
        PyArray1::from_vec(py, col(&|r| r.removed_volume_mm3.unwrap_or(f64::NAN))),
    )?;
    progress.set_item(
        "predicted_removed_volume_mm3",
        PyArray1::from_vec(py, col(&|r| r.predicted_removed_volume_mm3)),
    )?;
    progress.set_item("iou", PyArray1::from_vec(py, col(&|r| r.iou.unwrap_or(f64::NAN))))?;
    progress.set_item("predicted_iou", PyArray1::from_vec(py, col(&|r| r.predicted_iou)))?;
    out.set_item("progress", progress)?;
    Ok(out)
}

/// One planning tree from the initial surface, as `rats plan --json` reports it.
#[pyfunction]
#[pyo3(signature = (scenario, seed=1, backend="auto", nodes=None))]
fn plan<'py>(
    py: Python<'py>,
    scenario: &Bound<'py, PyAny>,
    seed: u64,
    backend: &str,
    nodes: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let sc = scenario_arg(py, scenario)?;
    let choice = backend_choice(backend)?;
    let laser = sc.planner_laser();
    let (v, plan, predicted, scene) = py
        .detach(|| -> Result<_, Failure> {
            let b = Backend::open(choice)?;
            let scene = sc.build_scene(seed)?;
            let planner = Planner::new(&scene, &laser, &sc.file.planner, b.evaluator());
            let plan = planner.plan_tree(&scene.z0, nodes.unwrap_or(sc.file.planner.nodes), seed);
            let z = planner::predict_surface(&scene.z0, &laser, &plan.shots)?;
            let pm = metrics::compute(&scene, &z.z_mm);
            let v = json!({"scenario": sc.file.name, "seed": seed, "backend": b.evaluator().name(), "adapter": b.adapter,
                           "nodes": plan.nodes, "evaluations": plan.evaluations, "rejected": plan.rejected, "rounds": plan.rounds,
                           "max_depth": plan.max_depth, "tree_ms": plan.wall_s * 1e3, "root_cost_mm": plan.root_cost,
                           "best_cost_mm": plan.best_cost, "predicted": pm});
            Ok((v, plan, z, scene))
        })
        .map_err(|f| failure(py, f))?;
    let out = to_py(py, &v)?.cast_into::<PyDict>()?;
    out.set_item("shots", shots_array(py, &plan.shots, &laser)?)?;
    out.set_item("grid", grid_dict(py, scene.grid())?)?;
    out.set_item("predicted_surface", field(py, scene.grid(), &predicted.z_mm)?)?;
    Ok(out)
}

/// Fits one crater's point cloud (`(N, 3)`, mm) as `rats fit` does: the super-Gaussian
/// with P free, with P fixed (at `p`, else at the free fit's P) and the Gaussian.
#[pyfunction(name = "fit")]
#[pyo3(signature = (points, energy_j, phi_j=None, p=None))]
fn fit_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    energy_j: f64,
    phi_j: Option<f64>,
    p: Option<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let shape = points.shape();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "points: an (N, 3) array of x, y, z (mm), not shape {shape:?}"
        )));
    }
    let a = points.as_array();
    let pts: Vec<[f64; 3]> = a.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
    let phi = phi_j.unwrap_or(LtiParams::default().phi_j);
    let craters = vec![("points".to_string(), energy_j, pts)];
    let (rows, p_fixed) = py.detach(|| fit::fit_table(&craters, phi, p)).map_err(|e| match e {
        EngineError::InvalidField { .. } => PyValueError::new_err(e.to_string()),
        e => engine_err(py, e),
    })?;
    let mut v = serde_json::to_value(&rows[0]).map_err(|e| RatsError::new_err(e.to_string()))?;
    v["p_fixed"] = json!(p_fixed);
    v["phi_j"] = json!(phi);
    if let Some(o) = v.as_object_mut() {
        o.remove("source");
    }
    to_py(py, &v)
}

/// A synthetic crater from the model (the fit's test bench, as `rats fit --synthesize`):
/// an `(N, 3)` array on a lateral grid of `pitch_mm` over `±half_mm` around `center_mm`,
/// with seeded normal noise of `noise_mm` on z.
#[pyfunction]
#[pyo3(signature = (energy_j, a_mm_per_j=0.334, sigma_mm=0.473, p=12.73, phi_j=None, center_mm=(0.0, 0.0), half_mm=1.2, pitch_mm=0.02, noise_mm=0.02, seed=1))]
#[allow(clippy::too_many_arguments)]
fn synth_crater<'py>(
    py: Python<'py>,
    energy_j: f64,
    a_mm_per_j: f64,
    sigma_mm: f64,
    p: f64,
    phi_j: Option<f64>,
    center_mm: (f64, f64),
    half_mm: f64,
    pitch_mm: f64,
    noise_mm: f64,
    seed: u64,
) -> PyResult<Bound<'py, PyAny>> {
    if !(pitch_mm > 0.0 && half_mm > 0.0 && half_mm / pitch_mm <= 5000.0) {
        return Err(PyValueError::new_err(format!(
            "half_mm {half_mm} / pitch_mm {pitch_mm}: both > 0 and at most 5000 points a side"
        )));
    }
    let lti = LtiParams {
        a_mm_per_j,
        sigma_mm,
        p,
        phi_j: phi_j.unwrap_or(LtiParams::default().phi_j),
        ..LtiParams::default()
    };
    let pts = py.detach(|| {
        fit::synth_crater(
            &lti,
            energy_j,
            [center_mm.0, center_mm.1],
            half_mm,
            pitch_mm,
            noise_mm,
            seed,
        )
    });
    let n = pts.len();
    let flat: Vec<f64> = pts.into_iter().flatten().collect();
    Ok(PyArray1::from_vec(py, flat).reshape([n, 3])?.into_any())
}

/// The extension module.
#[pymodule]
fn _rats(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("RatsError", py.get_type::<RatsError>())?;
    m.add("ScenarioError", py.get_type::<ScenarioError>())?;
    m.add_class::<PyScenario>()?;
    m.add_function(wrap_pyfunction!(load_scenario, m)?)?;
    m.add_function(wrap_pyfunction!(_scenario_from_parts, m)?)?;
    m.add_function(wrap_pyfunction!(builtin_scenarios, m)?)?;
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(plan, m)?)?;
    m.add_function(wrap_pyfunction!(fit_points, m)?)?;
    m.add_function(wrap_pyfunction!(synth_crater, m)?)?;
    m.add_function(wrap_pyfunction!(camera::simulate_camera, m)?)?;
    m.add_function(wrap_pyfunction!(camera::roi, m)?)?;
    m.add_function(wrap_pyfunction!(sweeps::sweep_runs, m)?)?;
    m.add_function(wrap_pyfunction!(sweeps::run_sweep, m)?)?;
    m.add_function(wrap_pyfunction!(sweeps::summarize_sweep, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
