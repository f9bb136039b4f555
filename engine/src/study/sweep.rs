//! Parameter sweeps: a design (full-factorial grid, seeded random samples and/or named
//! cases) over any scenario field, on one or several scenarios, crossed with modes and
//! seeds. Runs are numbered in a fixed order, so a
//! shard `I/N` (runs with `index % N == I`) is the same slice on every machine and the
//! union of all shards is the whole sweep. Each run writes `runs/<index>/metrics.json`
//! atomically; a restarted sweep skips runs whose file exists.
//!
//! ```toml
//! scenario = "square_well"            # a file (relative to the sweep file) or a built-in
//! seeds = [1, 2, 3]                   # or seeds = { first = 1, count = 10 }
//! modes = ["feedforward", "feedback"] # default: the scenario's run.mode
//! ideal = false
//! [grid]                              # every combination
//! "planner.nodes" = [2000, 5000]
//! [random]                            # and/or seeded uniform samples in [lo, hi]
//! samples = 4
//! seed = 7
//! fields = { "planner.lambda" = [1.0, 4.0] }
//! ```
//!
//! Named cases change a few fields at a time (one-at-a-time designs: a sensitivity or a
//! mis-specification table), each crossed with the grid and random design (when any) and
//! run on every scenario of `scenarios`:
//!
//! ```toml
//! scenarios = ["../square_well.toml", "subsurface_sphere"]
//! seeds = { first = 1, count = 5 }
//! [[cases]]
//! name = "default"
//! [[cases]]
//! name = "heat 2x"
//! set = { "plant.heat_gain" = 1.0 }
//! ```

use crate::closed_loop::{self, RunOptions};
use crate::error::{EngineError, Result};
use crate::plan::Evaluator;
use crate::rng::rng_for;
use crate::scenario::{Mode, Override, Scenario, ScenarioSource};
use rand::Rng as _;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Most configurations (design points × modes) a sweep may have: 10 000. Each is built
/// and validated (its scene included) before any run starts, so the count must be bounded
/// before the design is expanded; the shipped sweeps have tens.
pub const MAX_SWEEP_CONFIGS: u64 = 10_000;

/// Most runs (configurations × seeds) a sweep may have: 1 000 000, about 10 CPU-days of
/// small-scenario runs; a design that multiplies out to more is a mistake (or a hostile
/// file) and is refused before anything is allocated for it.
pub const MAX_SWEEP_RUNS: u64 = 1_000_000;

#[derive(Deserialize)]
#[serde(untagged)]
enum Seeds {
    List(Vec<u64>),
    Range { first: u64, count: u64 },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RandomSpec {
    samples: usize,
    #[serde(default)]
    seed: u64,
    fields: BTreeMap<String, [f64; 2]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CaseSpec {
    name: String,
    #[serde(default)]
    set: BTreeMap<String, toml::Value>,
    /// The ideal plant for this case (default: the sweep's `ideal`).
    ideal: Option<bool>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    #[serde(default)]
    scenario: Option<String>,
    #[serde(default)]
    scenarios: Vec<String>,
    #[serde(default)]
    cases: Vec<CaseSpec>,
    seeds: Seeds,
    #[serde(default)]
    modes: Vec<Mode>,
    #[serde(default)]
    ideal: bool,
    #[serde(default)]
    grid: BTreeMap<String, Vec<toml::Value>>,
    random: Option<RandomSpec>,
}

/// One configuration: field overrides and a mode.
#[derive(Clone, Debug)]
pub struct Config {
    /// `(dotted field, value)` in a fixed order.
    pub fields: Vec<(String, toml::Value)>,
    /// Mode of the runs.
    pub mode: Mode,
    /// The named case (`[[cases]]`) it belongs to, if any.
    pub case: Option<String>,
    /// Its runs simulate the ideal plant.
    pub ideal: bool,
    /// The scenario with the overrides applied (validated).
    pub scenario: Scenario,
}

/// One run of the sweep.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RunId {
    /// Position in the whole sweep.
    pub index: usize,
    /// Configuration.
    pub config: usize,
    /// Seed.
    pub seed: u64,
}

/// A validated sweep.
#[derive(Debug)]
pub struct Sweep {
    /// Configurations.
    pub configs: Vec<Config>,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Ideal plant for every run.
    pub ideal: bool,
    /// Swept field names, in column order.
    pub columns: Vec<String>,
}

impl Sweep {
    /// Reads and validates a sweep file: every configuration's scenario is built and
    /// checked before any run starts.
    pub fn from_path(path: &Path) -> Result<Self> {
        Self::from_path_with(path, &[])
    }

    /// [`Sweep::from_path`] with `overrides` on top of every configuration (`--set`).
    pub fn from_path_with(path: &Path, overrides: &[Override]) -> Result<Self> {
        let text = crate::input::read_text(path, crate::input::MAX_CONFIG_BYTES, "a sweep file")?;
        let base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_text_with(&text, &path.display().to_string(), &base_dir, overrides)
    }

    /// [`Sweep::from_path`] on a sweep's text: `src` names it in errors, `base_dir` is the
    /// folder its `scenario` path resolves against.
    pub fn from_text(text: &str, src: &str, base_dir: &Path) -> Result<Self> {
        Self::from_text_with(text, src, base_dir, &[])
    }

    /// [`Sweep::from_text`] with `overrides` on top of every configuration.
    pub fn from_text_with(text: &str, src: &str, base_dir: &Path, overrides: &[Override]) -> Result<Self> {
        let src = src.to_string();
        let parse = |m: String| EngineError::ParseScenario {
            path: src.clone(),
            message: m,
        };
        let invalid = |field: &str, value: String, reason: String| EngineError::InvalidField {
            path: src.clone(),
            field: field.into(),
            value,
            reason,
        };
        let f: SweepFile = toml::from_str(text).map_err(|e| parse(e.to_string().trim_end().into()))?;
        let names: Vec<(String, String)> = match (&f.scenario, f.scenarios.is_empty()) {
            (Some(one), true) => vec![("scenario".into(), one.clone())],
            (None, false) => f
                .scenarios
                .iter()
                .enumerate()
                .map(|(k, n)| (format!("scenarios[{k}]"), n.clone()))
                .collect(),
            (Some(_), false) => {
                return Err(invalid(
                    "scenarios",
                    format!("{:?}", f.scenarios),
                    "give `scenario` or `scenarios`, not both".into(),
                ))
            }
            (None, true) => {
                return Err(invalid(
                    "scenario",
                    "(none)".into(),
                    "a sweep needs `scenario` or `scenarios`".into(),
                ))
            }
        };
        let mut bases = Vec::new();
        for (field, name) in &names {
            let path = base_dir.join(name);
            let base = if path.exists() {
                ScenarioSource::read(&path)?
            } else if let Some(b) = ScenarioSource::builtin(name) {
                b
            } else {
                return Err(invalid(
                    field,
                    name.clone(),
                    "no such file (relative to the sweep file) and not a built-in scenario".into(),
                ));
            };
            // Errors of a configuration name the sweep file, then the scenario and overrides.
            let base = ScenarioSource {
                source: format!("{src} (scenario {})", base.source),
                ..base
            };
            toml::from_str::<toml::Table>(&base.text).map_err(|e| parse(format!("{}: {e}", base.source)))?;
            bases.push(base);
        }
        for (k, c) in f.cases.iter().enumerate() {
            if c.name.trim().is_empty() || f.cases[..k].iter().any(|o| o.name == c.name) {
                return Err(invalid(
                    &format!("cases[{k}].name"),
                    format!("{:?}", c.name),
                    "every case needs a name of its own".into(),
                ));
            }
        }
        // The design's size, counted before anything is expanded.
        let n_seeds = match &f.seeds {
            Seeds::List(v) => v.len() as u64,
            Seeds::Range { first, count } => {
                if first.checked_add(*count).is_none() {
                    return Err(invalid(
                        "seeds",
                        format!("{{ first = {first}, count = {count} }}"),
                        "first + count must stay below 2^64".into(),
                    ));
                }
                *count
            }
        };
        let n_points = f
            .grid
            .values()
            .try_fold(1u64, |acc, v| acc.checked_mul(v.len() as u64))
            .and_then(|g| match &f.random {
                Some(r) => g.checked_mul(r.samples as u64),
                None => Some(g),
            });
        let n_configs = n_points
            .and_then(|p| p.checked_mul(f.modes.len().max(1) as u64))
            .and_then(|p| p.checked_mul(f.cases.len().max(1) as u64))
            .and_then(|p| p.checked_mul(bases.len() as u64));
        match n_configs {
            Some(c) if c <= MAX_SWEEP_CONFIGS => {}
            _ => {
                return Err(invalid(
                    "grid",
                    n_configs.map_or("more than 2^64".into(), |c| c.to_string()) + " configurations",
                    format!(
                        "the design (grid values × random.samples × cases × modes × scenarios) may have at most {MAX_SWEEP_CONFIGS}"
                    ),
                ))
            }
        }
        match n_configs.and_then(|c| c.checked_mul(n_seeds)) {
            Some(r) if r <= MAX_SWEEP_RUNS => {}
            r => {
                return Err(invalid(
                    "seeds",
                    r.map_or("more than 2^64".into(), |r| r.to_string()) + " runs",
                    format!("configurations × seeds may be at most {MAX_SWEEP_RUNS}"),
                ))
            }
        }
        let seeds: Vec<u64> = match f.seeds {
            Seeds::List(v) => v,
            Seeds::Range { first, count } => (first..first + count).collect(),
        };
        if seeds.is_empty() {
            return Err(invalid("seeds", "[]".into(), "at least one seed".into()));
        }
        // Design points: the grid's cartesian product, then the random samples.
        let mut points: Vec<Vec<(String, toml::Value)>> = vec![Vec::new()];
        for (field, values) in &f.grid {
            if values.is_empty() {
                return Err(invalid(
                    &format!("grid.\"{field}\""),
                    "[]".into(),
                    "at least one value".into(),
                ));
            }
            points = points
                .iter()
                .flat_map(|p| {
                    values
                        .iter()
                        .map(move |v| [p.clone(), vec![(field.clone(), v.clone())]].concat())
                })
                .collect();
        }
        let mut columns: Vec<String> = f.grid.keys().cloned().collect();
        if let Some(r) = &f.random {
            if r.samples == 0 {
                return Err(invalid("random.samples", "0".into(), "at least 1".into()));
            }
            let mut rng = rng_for(r.seed, "sweep-random", 0);
            let base = points;
            points = Vec::new();
            for _ in 0..r.samples {
                let draw: Vec<(String, toml::Value)> = r
                    .fields
                    .iter()
                    .map(|(k, [lo, hi])| {
                        let v = if lo < hi { rng.random_range(*lo..*hi) } else { *lo };
                        (k.clone(), toml::Value::Float(v))
                    })
                    .collect();
                for p in &base {
                    points.push([p.clone(), draw.clone()].concat());
                }
            }
            columns.extend(r.fields.keys().cloned());
        }
        let modes = if f.modes.is_empty() {
            vec![None]
        } else {
            f.modes.iter().map(|m| Some(*m)).collect()
        };
        // Each named case's fields on top of every design point.
        type Case = (Option<String>, Vec<(String, toml::Value)>, bool);
        let cases: Vec<Case> = if f.cases.is_empty() {
            vec![(None, Vec::new(), f.ideal)]
        } else {
            f.cases
                .iter()
                .map(|c| {
                    (
                        Some(c.name.clone()),
                        c.set.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
                        c.ideal.unwrap_or(f.ideal),
                    )
                })
                .collect()
        };
        let mut configs = Vec::new();
        for base in &bases {
            for (case, set, ideal) in &cases {
                for p in &points {
                    let fields = [p.clone(), set.clone()].concat();
                    let scenario = base.build(&[fields.clone(), overrides.to_vec()].concat())?;
                    scenario.build_scene(seeds[0])?;
                    for m in &modes {
                        let mode = m.unwrap_or(scenario.file.run.mode);
                        configs.push(Config {
                            fields: fields.clone(),
                            mode,
                            case: case.clone(),
                            ideal: *ideal,
                            scenario: scenario.clone(),
                        });
                    }
                }
            }
        }
        Ok(Sweep {
            configs,
            seeds,
            ideal: f.ideal,
            columns,
        })
    }

    /// Every run, in sweep order (configuration-major, seed-minor).
    pub fn runs(&self) -> Vec<RunId> {
        let mut out = Vec::new();
        for c in 0..self.configs.len() {
            for &seed in &self.seeds {
                out.push(RunId {
                    index: out.len(),
                    config: c,
                    seed,
                });
            }
        }
        out
    }

    /// The runs of shard `i` of `n`.
    pub fn shard(&self, i: usize, n: usize) -> Vec<RunId> {
        self.runs().into_iter().filter(|r| r.index % n == i).collect()
    }

    /// Writes the design (configurations and columns) so `summarize` can label rows.
    pub fn write_design(&self, out: &Path) -> Result<()> {
        let configs: Vec<serde_json::Value> = self
            .configs
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let fields: serde_json::Map<String, serde_json::Value> = c
                    .fields
                    .iter()
                    .map(|(f, v)| (f.clone(), serde_json::Value::String(v.to_string())))
                    .collect();
                serde_json::json!({"config": k, "scenario": c.scenario.file.name, "case": c.case, "ideal": c.ideal, "mode": c.mode.to_string(), "fields": fields})
            })
            .collect();
        let v = serde_json::json!({"columns": self.columns, "seeds": self.seeds, "ideal": self.ideal, "configs": configs, "runs": self.runs().len()});
        write_atomic(
            &out.join("design.json"),
            &(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"),
        )
    }

    /// Runs `ids` (skipping those already done) on `jobs` threads; `done` is called after
    /// each finished or skipped run. Returns how many were run now.
    pub fn execute(
        &self,
        ids: &[RunId],
        out: &Path,
        jobs: usize,
        evaluator: &dyn Evaluator,
        done: &(dyn Fn(RunId, bool) + Sync),
    ) -> Result<usize> {
        use rayon::prelude::*;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(jobs.max(1))
            .build()
            .map_err(|e| EngineError::Array {
                path: out.into(),
                message: e.to_string(),
            })?;
        let results: Vec<Result<bool>> = pool.install(|| {
            ids.par_iter()
                .map(|id| {
                    let dir = out.join("runs").join(format!("{:06}", id.index));
                    let path = dir.join("metrics.json");
                    if path.exists() {
                        done(*id, false);
                        return Ok(false);
                    }
                    let c = &self.configs[id.config];
                    let scene = c.scenario.build_scene(id.seed)?;
                    let r = closed_loop::simulate(
                        &c.scenario,
                        &scene,
                        RunOptions::simulation(c.mode, c.ideal, id.seed),
                        evaluator,
                        &mut |_| {},
                    )?;
                    let mut m = r.metrics_json(
                        &c.scenario.file.name,
                        c.mode,
                        id.seed,
                        c.ideal,
                        evaluator.name(),
                        scene.grid(),
                    );
                    m["run"] = id.index.into();
                    m["config"] = id.config.into();
                    for (f, v) in &c.fields {
                        m[f.as_str()] = serde_json::Value::String(v.to_string());
                    }
                    if let Some(case) = &c.case {
                        m["case"] = case.as_str().into();
                    }
                    std::fs::create_dir_all(&dir).map_err(|source| EngineError::Write {
                        path: dir.clone(),
                        source,
                    })?;
                    write_atomic(&path, &(serde_json::to_string_pretty(&m).unwrap_or_default() + "\n"))?;
                    done(*id, true);
                    Ok(true)
                })
                .collect()
        });
        let mut ran = 0;
        for r in results {
            ran += r? as usize;
        }
        Ok(ran)
    }
}

/// `replan_ms: {median, p95, max, count}` as the columns `replan_ms_median`, `replan_ms_p95`
/// and `replan_ms_max` of `results.csv` (absent for a run that planned nothing); a null
/// `oct_fields` (a sweep's runs scan one field) is no column.
fn flatten_replan_ms(mut v: serde_json::Value) -> serde_json::Value {
    if let Some(o) = v.as_object_mut() {
        if o.get("oct_fields").is_some_and(|f| f.is_null()) {
            o.remove("oct_fields");
        }
        if let Some(serde_json::Value::Object(l)) = o.remove("replan_ms") {
            for k in ["median", "p95", "max"] {
                if let Some(x) = l.get(k) {
                    o.insert(format!("replan_ms_{k}"), x.clone());
                }
            }
        }
    }
    v
}

fn write_atomic(path: &Path, text: &str) -> Result<()> {
    // A temporary name of this process and call: the batches of one sweep on a cluster
    // (`rats.cluster.sweep_on_dask`) write the same `design.json` at once, and with one
    // shared `.tmp` name one batch's rename found the file already renamed by another.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let k = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("json.{}.{k}.tmp", std::process::id()));
    std::fs::write(&tmp, text).map_err(|source| EngineError::Write {
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, path).map_err(|source| EngineError::Write {
        path: path.into(),
        source,
    })
}

/// Columns of `results.csv` that depend on the machine, not on the design and seed.
pub const TIMING_COLUMNS: [&str; 6] = [
    "wall_s",
    "evaluations_per_s",
    "backend",
    "replan_ms_median",
    "replan_ms_p95",
    "replan_ms_max",
];

/// Collects every `runs/*/metrics.json` under `out` into `results.csv` (one row per run,
/// in run order), `summary.csv` (mean ± sd per configuration) and, when both modes ran,
/// [`PAIRED_CSV`] (feedback − feedforward per design point, paired by seed, with a 95 %
/// t-interval); returns the summary rows.
pub fn summarize(out: &Path) -> Result<Vec<BTreeMap<String, String>>> {
    let runs_dir = out.join("runs");
    let rd = std::fs::read_dir(&runs_dir).map_err(|source| EngineError::ReadScenario {
        path: runs_dir.clone(),
        source,
    })?;
    let mut rows: Vec<serde_json::Value> = Vec::new();
    for e in rd.flatten() {
        let p = e.path().join("metrics.json");
        if p.is_file() {
            let t = crate::input::read_text(&p, crate::input::MAX_CONFIG_BYTES, "a run's metrics.json")?;
            let v: serde_json::Value = serde_json::from_str(&t).map_err(|e| EngineError::Array {
                path: p.clone(),
                message: e.to_string(),
            })?;
            rows.push(flatten_replan_ms(v));
        }
    }
    rows.sort_by_key(|r| r["run"].as_u64().unwrap_or(u64::MAX));
    let mut cols: Vec<String> = Vec::new();
    for r in &rows {
        if let Some(o) = r.as_object() {
            for (k, v) in o {
                if !v.is_object() && !cols.contains(k) {
                    cols.push(k.clone());
                }
            }
        }
    }
    // One CSV field per value: commas inside strings and arrays become ';'.
    let cell = |v: &serde_json::Value| match v {
        serde_json::Value::String(s) => s.replace(',', ";"),
        serde_json::Value::Null => String::new(),
        other => other.to_string().replace(',', ";"),
    };
    let mut csv = cols.join(",") + "\n";
    for r in &rows {
        csv += &(cols.iter().map(|c| cell(&r[c.as_str()])).collect::<Vec<_>>().join(",") + "\n");
    }
    std::fs::write(out.join("results.csv"), csv).map_err(|source| EngineError::Write {
        path: out.join("results.csv"),
        source,
    })?;
    // Mean ± sd per configuration.
    let metrics = [
        "iou",
        "overcut_pct",
        "undercut_pct",
        "rmse_mm",
        "mae_mm",
        "shots",
        "predicted_iou",
        "true_constraint_violations",
        "collateral_mm3",
        "max_overcut_mm",
    ];
    let mut by_config: BTreeMap<u64, Vec<&serde_json::Value>> = BTreeMap::new();
    for r in &rows {
        by_config.entry(r["config"].as_u64().unwrap_or(0)).or_default().push(r);
    }
    let label_cols: Vec<String> = cols
        .iter()
        .filter(|c| c.contains('.') || ["mode", "scenario", "case", "ideal"].contains(&c.as_str()))
        .cloned()
        .collect();
    let mut summary = Vec::new();
    for (cfg, rs) in &by_config {
        let mut row = BTreeMap::new();
        row.insert("config".to_string(), cfg.to_string());
        row.insert("runs".to_string(), rs.len().to_string());
        for c in &label_cols {
            row.insert(c.clone(), cell(&rs[0][c.as_str()]));
        }
        for m in metrics {
            let v: Vec<f64> = rs.iter().filter_map(|r| r[m].as_f64()).collect();
            let n = v.len().max(1) as f64;
            let mean = v.iter().sum::<f64>() / n;
            let sd = if v.len() > 1 {
                (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
            } else {
                0.0
            };
            row.insert(format!("{m}_mean"), format!("{mean:.6}"));
            row.insert(format!("{m}_sd"), format!("{sd:.6}"));
        }
        // Safety at a glance: the worst run's violated cells and how the runs ended.
        let worst = rs.iter().filter_map(|r| r["true_constraint_violations"].as_u64()).max();
        row.insert(
            "true_constraint_violations_max".into(),
            worst.map(|w| w.to_string()).unwrap_or_default(),
        );
        let mut stops: BTreeMap<String, usize> = BTreeMap::new();
        for r in rs {
            *stops
                .entry(r["stop_reason"].as_str().unwrap_or("?").to_string())
                .or_default() += 1;
        }
        let stops: Vec<String> = stops.iter().map(|(k, n)| format!("{k}:{n}")).collect();
        row.insert("stop_reasons".into(), stops.join(" "));
        summary.push(row);
    }
    write_table(&out.join("summary.csv"), &summary)?;
    // Feedback − feedforward per design point, paired by seed (common random numbers).
    let paired = crate::study::sweep_paired::paired_differences(&rows, &label_cols);
    write_table(&out.join(PAIRED_CSV), &paired)?;
    Ok(summary)
}

/// Writes `rows` (all with the first row's columns) as CSV at `path`; nothing when empty.
fn write_table(path: &Path, rows: &[BTreeMap<String, String>]) -> Result<()> {
    let Some(first) = rows.first() else { return Ok(()) };
    let keys: Vec<&String> = first.keys().collect();
    let mut s = keys.iter().map(|k| k.as_str()).collect::<Vec<_>>().join(",") + "\n";
    for r in rows {
        s += &(keys
            .iter()
            .map(|k| r.get(*k).cloned().unwrap_or_default())
            .collect::<Vec<_>>()
            .join(",")
            + "\n");
    }
    std::fs::write(path, s).map_err(|source| EngineError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// The paired feedback − feedforward differences `summarize` writes when the sweep ran
/// both modes (`sweep_paired::paired_differences`).
pub const PAIRED_CSV: &str = "paired.csv";

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("sweep.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn every_shipped_sweep_file_loads_and_validates() {
        // The README's sweep commands name these files: a misspelt field or a value a
        // scenario refuses fails here, not on a user's machine.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/sweeps");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                let s = Sweep::from_path(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                assert!(!s.runs().is_empty(), "{} has no runs", p.display());
                n += 1;
            }
        }
        assert!(n >= 3, "{n} sweep files in {}", dir.display());
    }

    #[test]
    fn design_is_the_grid_product_times_modes_and_seeds() {
        let dir = std::env::temp_dir().join(format!("rats-sweep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = write(&dir, "scenario = \"square_well\"\nseeds = { first = 3, count = 2 }\nmodes = [\"feedforward\", \"feedback\"]\n[grid]\n\"planner.nodes\" = [500, 800]\n\"plant.debris_loss_per_shot\" = [0.0, 0.01, 0.02]\n");
        let s = Sweep::from_path(&p).unwrap();
        assert_eq!(s.configs.len(), 2 * 3 * 2);
        assert_eq!(s.runs().len(), 24);
        assert_eq!(s.seeds, vec![3, 4]);
        assert_eq!(s.configs[0].scenario.file.planner.nodes, 500);
        assert_eq!(s.configs.last().unwrap().scenario.file.plant.debris_loss_per_shot, 0.02);
        let shards: Vec<usize> = (0..3).map(|i| s.shard(i, 3).len()).collect();
        assert_eq!(shards, vec![8, 8, 8]);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn cases_run_one_at_a_time_on_every_scenario_and_are_named() {
        let dir = std::env::temp_dir().join(format!("rats-sweep-cases-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = write(
            &dir,
            "scenarios = [\"square_well\", \"subsurface_sphere\"]\nseeds = [1, 2]\n\
             [[cases]]\nname = \"default\"\n\
             [[cases]]\nname = \"heat 2x\"\nset = { \"plant.heat_gain\" = 1.0 }\n\
             [[cases]]\nname = \"no drift, no debris\"\nset = { \"plant.drift_sd_pct_per_min\" = 0.0, \"plant.debris_loss_per_shot\" = 0.0 }\n",
        );
        let s = Sweep::from_path(&p).unwrap();
        assert_eq!((s.configs.len(), s.runs().len()), (2 * 3, 12));
        let c = &s.configs[1];
        assert_eq!(
            (c.scenario.file.name.as_str(), c.case.as_deref()),
            ("square_well", Some("heat 2x"))
        );
        assert_eq!(c.scenario.file.plant.heat_gain, 1.0);
        let last = s.configs.last().unwrap();
        assert_eq!(last.scenario.file.name, "subsurface_sphere");
        assert_eq!(
            (
                last.scenario.file.plant.debris_loss_per_shot,
                last.scenario.file.plant.drift_sd_pct_per_min
            ),
            (0.0, 0.0)
        );
        assert_eq!(
            s.configs[3].scenario.file.plant.heat_gain,
            crate::plant::PlantParams::default().heat_gain
        );
        // Two cases of one name, or both `scenario` and `scenarios`, are errors naming the field.
        let dup = write(
            &dir,
            "scenario = \"square_well\"\nseeds = [1]\n[[cases]]\nname = \"a\"\n[[cases]]\nname = \"a\"\n",
        );
        let e = Sweep::from_path(&dup).unwrap_err().to_string();
        assert!(e.contains("cases[1].name"), "{e}");
        let both = write(
            &dir,
            "scenario = \"square_well\"\nscenarios = [\"square_well\"]\nseeds = [1]\n",
        );
        let e = Sweep::from_path(&both).unwrap_err().to_string();
        assert!(e.contains("scenarios"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn random_design_is_seeded_and_within_bounds() {
        let dir = std::env::temp_dir().join(format!("rats-sweep-rnd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = "scenario = \"square_well\"\nseeds = [1, 2]\n[grid]\n\"planner.nodes\" = [400, 600]\n[random]\nsamples = 5\nseed = 9\nfields = { \"planner.lambda\" = [1.0, 4.0], \"plant.speckle_sd_mm\" = [0.0, 0.05] }\n";
        let p = write(&dir, text);
        let a = Sweep::from_path(&p).unwrap();
        let b = Sweep::from_path(&p).unwrap();
        assert_eq!(a.configs.len(), 2 * 5);
        assert_eq!(a.runs().len(), 20);
        for (x, y) in a.configs.iter().zip(&b.configs) {
            assert_eq!(
                x.scenario.file.planner.lambda, y.scenario.file.planner.lambda,
                "same seed, same design"
            );
            assert!((1.0..4.0).contains(&x.scenario.file.planner.lambda));
            assert!((0.0..0.05).contains(&x.scenario.file.plant.speckle_sd_mm));
        }
        let lambdas: std::collections::BTreeSet<u64> = a
            .configs
            .iter()
            .map(|c| c.scenario.file.planner.lambda.to_bits())
            .collect();
        assert_eq!(lambdas.len(), 5, "five distinct samples");
        assert_eq!(
            a.columns,
            vec!["planner.nodes", "planner.lambda", "plant.speckle_sd_mm"]
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn unknown_field_or_wrong_type_is_rejected_before_any_run() {
        let dir = std::env::temp_dir().join(format!("rats-sweep-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = write(
            &dir,
            "scenario = \"square_well\"\nseeds = [1]\n[grid]\n\"planner.nodez\" = [500]\n",
        );
        let e = Sweep::from_path(&p).unwrap_err().to_string();
        assert!(e.contains("nodez") && e.contains("sweep.toml"), "{e}");
        let p = write(
            &dir,
            "scenario = \"square_well\"\nseeds = [1]\n[grid]\n\"planner.nodes\" = [\"many\"]\n",
        );
        let e = Sweep::from_path(&p).unwrap_err().to_string();
        assert!(e.contains("many") && e.contains("planner.nodes"), "{e}");
        let p = write(
            &dir,
            "scenario = \"square_well\"\nseeds = [1]\n[grid]\n\"planner.lambda\" = [0.5]\n",
        );
        let e = Sweep::from_path(&p).unwrap_err().to_string();
        assert!(e.contains("planner.lambda") && e.contains("0.5"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn designs_too_large_to_expand_are_refused_before_expanding() {
        let dir = std::env::temp_dir().join(format!("rats-sweep-huge-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (text, want) in [
            (
                "scenario = \"square_well\"\nseeds = { first = 1, count = 1000000000000 }\n",
                "1000000000000 runs",
            ),
            (
                "scenario = \"square_well\"\nseeds = { first = 18446744073709551615, count = 2 }\n",
                "2^64",
            ),
            (
                "scenario = \"square_well\"\nseeds = [1]\n[random]\nsamples = 1000000000000\nfields = { \"planner.lambda\" = [1.0, 4.0] }\n",
                "1000000000000 configurations",
            ),
        ] {
            let p = write(&dir, text);
            let e = Sweep::from_path(&p).unwrap_err().to_string();
            assert!(e.contains("sweep.toml") && e.contains(want), "{want}: {e}");
        }
        // A grid whose product overflows 2^64: 7 fields of 1000 values.
        let mut text = "scenario = \"square_well\"\nseeds = [1]\n[grid]\n".to_string();
        let values = (0..1000).map(|v| v.to_string()).collect::<Vec<_>>().join(", ");
        for k in 0..7 {
            text += &format!("\"planner.f{k}\" = [{values}]\n");
        }
        let e = Sweep::from_path(&write(&dir, &text)).unwrap_err().to_string();
        assert!(e.contains("more than 2^64 configurations"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
