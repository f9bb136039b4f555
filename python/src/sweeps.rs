//! Sweeps from Python: the runs of a sweep file, running (some of) them into a folder,
//! and summarising the folder — `rats sweep` and `rats sweep summarize`.

use crate::convert::{backend_choice, to_py};
use crate::{engine_err, failure, Failure};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use rats_engine::plan::backend::Backend;
use rats_engine::study::sweep::{self, Sweep};
use rats_engine::{study::report, study::sweep_plot};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

fn load_sweep(py: Python<'_>, path: &Path) -> PyResult<Sweep> {
    py.detach(|| Sweep::from_path(path)).map_err(|e| engine_err(py, e))
}

/// Every run of a sweep file, in sweep order: `index, config, seed, mode, fields`.
#[pyfunction]
pub(crate) fn sweep_runs<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    let s = load_sweep(py, &path)?;
    let runs: Vec<Value> = s
        .runs()
        .iter()
        .map(|r| {
            let c = &s.configs[r.config];
            let fields: serde_json::Map<String, Value> = c
                .fields
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or(Value::Null)))
                .collect();
            json!({"index": r.index, "config": r.config, "seed": r.seed, "mode": c.mode.to_string(), "fields": fields})
        })
        .collect();
    to_py(py, &Value::Array(runs))
}

/// A summary row's cell as a number where it reads as one.
fn cell(v: &str) -> Value {
    if let Ok(i) = v.parse::<i64>() {
        return json!(i);
    }
    match v.parse::<f64>() {
        Ok(f) if f.is_finite() => json!(f),
        _ => json!(v),
    }
}

/// `summary.csv`, `results.csv`, `summary_plot.json` and (with `plot`) `summary.png`, as
/// `rats sweep summarize` writes them.
fn summarize_dir(out: &Path, plot: bool) -> Result<Value, Failure> {
    let rows = sweep::summarize(out)?;
    if rows.is_empty() {
        return Err(Failure::Other(format!(
            "{}: no finished runs under runs/",
            out.display()
        )));
    }
    let spec = sweep_plot::plot_spec(&rows, &sweep_plot::design_columns(out, &rows)?);
    sweep_plot::write_json(out, &spec)?;
    let png = out.join("summary.png");
    let (png, plot_error) = if plot {
        match report::draw_sweep_summary(&spec, &png) {
            Ok(()) => (Some(png.display().to_string()), None),
            Err(e) => (None, Some(e.to_string())),
        }
    } else {
        (None, None)
    };
    let summary: Vec<Value> = rows
        .iter()
        .map(|r| Value::Object(r.iter().map(|(k, v)| (k.clone(), cell(v))).collect()))
        .collect();
    Ok(json!({"summary": summary, "plot": spec, "summary_png": png, "plot_error": plot_error}))
}

/// Runs a sweep file (all of it, a shard `(i, n)`, and/or the run indices `runs`) into
/// `out`, as `rats sweep` does; finished runs are skipped. With `summarize`, the folder is
/// then summarised as `rats sweep summarize` does.
#[pyfunction(name = "sweep")]
#[pyo3(signature = (path, out, *, jobs=2, shard=None, runs=None, backend="auto", summarize=true))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_sweep<'py>(
    py: Python<'py>,
    path: PathBuf,
    out: PathBuf,
    jobs: usize,
    shard: Option<(usize, usize)>,
    runs: Option<Vec<usize>>,
    backend: &str,
    summarize: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let choice = backend_choice(backend)?;
    let s = load_sweep(py, &path)?;
    let (i, n) = shard.unwrap_or((0, 1));
    if n == 0 || i >= n {
        return Err(PyValueError::new_err(format!("shard ({i}, {n}): need 0 <= i < n")));
    }
    let total = s.runs().len();
    if let Some(bad) = runs.as_ref().and_then(|r| r.iter().find(|&&k| k >= total)) {
        return Err(PyValueError::new_err(format!(
            "runs: index {bad} is not a run of {} ({total} runs)",
            path.display()
        )));
    }
    let ids: Vec<_> = s
        .shard(i, n)
        .into_iter()
        .filter(|id| runs.as_ref().is_none_or(|r| r.contains(&id.index)))
        .collect();
    let v = py
        .detach(|| -> Result<Value, Failure> {
            let b = Backend::open(choice)?;
            std::fs::create_dir_all(&out)
                .map_err(|e| Failure::Other(format!("cannot create {}: {e}", out.display())))?;
            s.write_design(&out)?;
            let skipped = std::sync::atomic::AtomicUsize::new(0);
            let ran = s.execute(&ids, &out, jobs, b.evaluator(), &|_, fresh| {
                if !fresh {
                    skipped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            })?;
            let mut v =
                json!({"runs_total": total, "selected": ids.len(), "ran": ran, "skipped": skipped.into_inner()});
            if summarize {
                let sum = summarize_dir(&out, true)?;
                for k in ["summary", "plot", "summary_png", "plot_error"] {
                    v[k] = sum[k].clone();
                }
            }
            Ok(v)
        })
        .map_err(|f| failure(py, f))?;
    to_py(py, &v)
}

/// Summarises a sweep's output folder as `rats sweep summarize` does.
#[pyfunction]
#[pyo3(signature = (out, plot=true))]
pub(crate) fn summarize_sweep<'py>(py: Python<'py>, out: PathBuf, plot: bool) -> PyResult<Bound<'py, PyAny>> {
    let v = py.detach(|| summarize_dir(&out, plot)).map_err(|f| failure(py, f))?;
    to_py(py, &v)
}
