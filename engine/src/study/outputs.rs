//! The files of a run folder (`rats run --out DIR`), each format owned here: written and
//! read back by the same type, so the CLI, the report and other tools agree on them.
//!
//! | file | contents |
//! |---|---|
//! | `metrics.json` | [`crate::closed_loop::RunResult::metrics_json`] (+ `adapter`) |
//! | `shots.csv` | [`ShotsCsv`]: one row per executed shot |
//! | `progress.csv` | [`ProgressCsv`]: removed volume and IoU after every shot |
//! | `initial_surface.npy`, `objective.npy`, `constraint.npy` | the scene (f32, `(ny, nx)`) |
//! | `predicted_surface.npy` | the planner's final belief |
//! | `plan_constraint.npy` | the constraint the planner respected at the end |
//! | `final_surface.npy` | the true final surface (simulations only) |

use crate::closed_loop::{HistoryRow, RunResult};
use crate::error::{EngineError, Result};
use crate::model::heightfield::{Grid, Heightfield};
use crate::model::lti::Laser;
use crate::model::scene::Scene;
use crate::model::shot::Shot;
use std::path::Path;

/// `metrics.json`.
pub const METRICS_JSON: &str = "metrics.json";
/// `shots.csv`.
pub const SHOTS_CSV: &str = "shots.csv";
/// `progress.csv`.
pub const PROGRESS_CSV: &str = "progress.csv";
/// The initial surface.
pub const INITIAL_SURFACE_NPY: &str = "initial_surface.npy";
/// The objective.
pub const OBJECTIVE_NPY: &str = "objective.npy";
/// The true constraint (`-inf` where none).
pub const CONSTRAINT_NPY: &str = "constraint.npy";
/// The planner's final belief.
pub const PREDICTED_SURFACE_NPY: &str = "predicted_surface.npy";
/// The constraint the planner respected at the end (segmented, raised by the scan's
/// error, worst-case; `-inf` where none).
pub const PLAN_CONSTRAINT_NPY: &str = "plan_constraint.npy";
/// The true final surface.
pub const FINAL_SURFACE_NPY: &str = "final_surface.npy";

/// Largest `shots.csv` / `progress.csv` read: 64 MiB. `rats run` writes one ~60–90-byte
/// row per shot and a run has at most 100 000 shots (`run.max_shots`), so ~9 MB.
pub const MAX_RUN_CSV_BYTES: u64 = 64 << 20;

fn bad(path: &Path, message: String) -> EngineError {
    EngineError::RunFile {
        path: path.into(),
        message,
    }
}

fn write_text(path: &Path, text: String) -> Result<()> {
    std::fs::write(path, text).map_err(|source| EngineError::Write {
        path: path.into(),
        source,
    })
}

fn read_text(path: &Path, limit: u64, what: &'static str) -> Result<String> {
    crate::input::read_text(path, limit, what)
}

/// Splits a CSV body (header checked) into rows of fields.
fn csv_rows<'a>(path: &Path, text: &'a str, header: &str) -> Result<Vec<(usize, Vec<&'a str>)>> {
    let mut lines = text.lines();
    match lines.next() {
        Some(h) if h.trim() == header => {}
        other => {
            return Err(bad(
                path,
                format!("header {:?}, expected {header:?}", other.unwrap_or("")),
            ))
        }
    }
    let n = header.split(',').count();
    let mut rows = Vec::new();
    for (k, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != n {
            return Err(bad(path, format!("line {}: {} fields, expected {n}", k + 2, f.len())));
        }
        rows.push((k + 2, f));
    }
    Ok(rows)
}

fn num(path: &Path, line: usize, col: &str, v: &str) -> Result<f64> {
    v.parse::<f64>()
        .map_err(|e| bad(path, format!("line {line}, column `{col}` = {v:?}: {e}")))
}

/// `shots.csv`: `x_mm, y_mm, z_mm, tilt_x_rad, tilt_y_rad, duty_pct, energy_j` per shot
/// (`energy_j` is the duty cycle's mean energy under the run's laser, for readers; a
/// shot is read back from the other columns).
pub struct ShotsCsv;

impl ShotsCsv {
    /// The header line.
    pub const HEADER: &'static str = "x_mm,y_mm,z_mm,tilt_x_rad,tilt_y_rad,duty_pct,energy_j";

    /// Writes `shots`.
    pub fn write(path: &Path, shots: &[Shot], laser: &Laser) -> Result<()> {
        let mut csv = format!("{}\n", Self::HEADER);
        for s in shots {
            let e = laser.energy_j(s)?;
            csv += &format!(
                "{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{:.6}\n",
                s.x_mm, s.y_mm, s.z_mm, s.tilt_x_rad, s.tilt_y_rad, s.duty_pct, e
            );
        }
        write_text(path, csv)
    }

    /// Reads the shots back.
    pub fn read(path: &Path) -> Result<Vec<Shot>> {
        let text = read_text(path, MAX_RUN_CSV_BYTES, "a shots.csv")?;
        let cols: Vec<&str> = Self::HEADER.split(',').collect();
        csv_rows(path, &text, Self::HEADER)?
            .into_iter()
            .map(|(line, f)| {
                let v = |k: usize| num(path, line, cols[k], f[k]);
                Ok(Shot {
                    x_mm: v(0)?,
                    y_mm: v(1)?,
                    z_mm: v(2)?,
                    tilt_x_rad: v(3)?,
                    tilt_y_rad: v(4)?,
                    duty_pct: v(5)?,
                })
            })
            .collect()
    }
}

/// `progress.csv`: `shot, removed_volume_mm3, predicted_removed_volume_mm3, iou,
/// predicted_iou` after every shot (row 0: before the first); the true columns are empty
/// where the world has no truth (a real rig).
pub struct ProgressCsv;

impl ProgressCsv {
    /// The header line.
    pub const HEADER: &'static str = "shot,removed_volume_mm3,predicted_removed_volume_mm3,iou,predicted_iou";

    /// Writes the history.
    pub fn write(path: &Path, rows: &[HistoryRow]) -> Result<()> {
        let opt = |v: Option<f64>| v.map(|v| format!("{v:.6}")).unwrap_or_default();
        let mut csv = format!("{}\n", Self::HEADER);
        for h in rows {
            csv += &format!(
                "{},{},{:.6},{},{:.6}\n",
                h.shot,
                opt(h.removed_volume_mm3),
                h.predicted_removed_volume_mm3,
                opt(h.iou),
                h.predicted_iou
            );
        }
        write_text(path, csv)
    }

    /// Reads the history back.
    pub fn read(path: &Path) -> Result<Vec<HistoryRow>> {
        let text = read_text(path, MAX_RUN_CSV_BYTES, "a progress.csv")?;
        let cols: Vec<&str> = Self::HEADER.split(',').collect();
        csv_rows(path, &text, Self::HEADER)?
            .into_iter()
            .map(|(line, f)| {
                let v = |k: usize| num(path, line, cols[k], f[k]);
                let opt = |k: usize| if f[k].is_empty() { Ok(None) } else { v(k).map(Some) };
                let shot = v(0)?;
                if shot < 0.0 || shot.fract() != 0.0 {
                    return Err(bad(path, format!("line {line}, column `shot` = {shot}: not a count")));
                }
                Ok(HistoryRow {
                    shot: shot as usize,
                    removed_volume_mm3: opt(1)?,
                    predicted_removed_volume_mm3: v(2)?,
                    iou: opt(3)?,
                    predicted_iou: v(4)?,
                })
            })
            .collect()
    }
}

/// Writes a run folder: `metrics` (the `metrics.json` object), the shots, the history and
/// the surfaces. The report PNG is drawn separately ([`crate::study::report`]).
pub fn write_run(dir: &Path, metrics: &serde_json::Value, r: &RunResult, scene: &Scene, laser: &Laser) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| EngineError::Write {
        path: dir.into(),
        source,
    })?;
    let text = serde_json::to_string_pretty(metrics).map_err(|e| bad(&dir.join(METRICS_JSON), e.to_string()))?;
    write_text(&dir.join(METRICS_JSON), text + "\n")?;
    ShotsCsv::write(&dir.join(SHOTS_CSV), &r.shots, laser)?;
    ProgressCsv::write(&dir.join(PROGRESS_CSV), &r.history)?;
    let field = |z: &[f32]| Heightfield {
        grid: *scene.grid(),
        z_mm: z.to_vec(),
    };
    scene.z0.write_npy(&dir.join(INITIAL_SURFACE_NPY))?;
    field(&scene.target).write_npy(&dir.join(OBJECTIVE_NPY))?;
    field(&scene.constraint).write_npy(&dir.join(CONSTRAINT_NPY))?;
    r.belief.write_npy(&dir.join(PREDICTED_SURFACE_NPY))?;
    field(r.plan_constraint()).write_npy(&dir.join(PLAN_CONSTRAINT_NPY))?;
    let final_path = dir.join(FINAL_SURFACE_NPY);
    match &r.final_surface {
        Some(t) => t.write_npy(&final_path)?,
        None if final_path.exists() => std::fs::remove_file(&final_path).map_err(|source| EngineError::Write {
            path: final_path.clone(),
            source,
        })?,
        None => {}
    }
    Ok(())
}

/// Reads `metrics.json` of a run folder.
pub fn read_metrics(dir: &Path) -> Result<serde_json::Value> {
    let path = dir.join(METRICS_JSON);
    let text = read_text(&path, crate::input::MAX_CONFIG_BYTES, "a metrics.json")?;
    serde_json::from_str(&text).map_err(|e| bad(&path, e.to_string()))
}

/// The grid recorded in a `metrics.json` object, within the heightfield ceiling.
pub fn grid_of(metrics: &serde_json::Value, path: &Path) -> Result<Grid> {
    let g: Grid = serde_json::from_value(metrics["grid"].clone())
        .map_err(|e| bad(path, format!("field `grid` is missing or malformed: {e}")))?;
    let max = crate::model::heightfield::MAX_HEIGHTFIELD_CELLS;
    if g.nx < 2 || g.ny < 2 || (g.nx as u64).saturating_mul(g.ny as u64) > max {
        return Err(bad(
            path,
            format!(
                "grid {} × {}: must be at least 2 × 2 and at most {max} cells",
                g.nx, g.ny
            ),
        ));
    }
    if !(g.spacing_mm.is_finite() && g.spacing_mm > 0.0 && g.origin_mm.iter().all(|v| v.is_finite())) {
        return Err(bad(
            path,
            format!(
                "grid spacing {} / origin {:?}: must be finite, spacing > 0",
                g.spacing_mm, g.origin_mm
            ),
        ));
    }
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shots_and_progress_read_back_what_was_written() {
        let dir = std::env::temp_dir().join(format!("rats-outputs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let laser = Laser {
            lti: crate::LtiParams::default(),
            exposure_s: 1.5,
            incidence: false,
        };
        let shots = vec![
            Shot {
                x_mm: 0.25,
                y_mm: -1.5,
                z_mm: -0.125,
                tilt_x_rad: 0.0625,
                tilt_y_rad: -0.125,
                duty_pct: 42.5,
            },
            Shot {
                x_mm: 1.0,
                y_mm: 2.0,
                z_mm: 0.0,
                tilt_x_rad: 0.0,
                tilt_y_rad: 0.0,
                duty_pct: 100.0,
            },
        ];
        ShotsCsv::write(&dir.join(SHOTS_CSV), &shots, &laser).unwrap();
        assert_eq!(ShotsCsv::read(&dir.join(SHOTS_CSV)).unwrap(), shots);
        let rows = vec![
            HistoryRow {
                shot: 0,
                removed_volume_mm3: Some(0.0),
                predicted_removed_volume_mm3: 0.0,
                iou: Some(0.0),
                predicted_iou: 0.0,
            },
            HistoryRow {
                shot: 1,
                removed_volume_mm3: None,
                predicted_removed_volume_mm3: 1.5,
                iou: None,
                predicted_iou: 0.25,
            },
        ];
        ProgressCsv::write(&dir.join(PROGRESS_CSV), &rows).unwrap();
        assert_eq!(ProgressCsv::read(&dir.join(PROGRESS_CSV)).unwrap(), rows);
        std::fs::write(dir.join("bad.csv"), format!("{}\n1,2,x,4,5\n", ProgressCsv::HEADER)).unwrap();
        let e = ProgressCsv::read(&dir.join("bad.csv")).unwrap_err().to_string();
        assert!(
            e.contains("bad.csv") && e.contains("predicted_removed_volume_mm3") && e.contains("\"x\""),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
