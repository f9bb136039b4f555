//! The executable plan file (`rats plan --out PLAN.json` writes it, `rats execute` reads it).
//!
//! JSON, one object, unknown fields rejected at every level:
//!
//! ```json
//! {
//!   "format": "rats-plan", "version": 1, "frame": "tissue",
//!   "scenario": "square_well", "seed": 1,
//!   "bounds_mm": [-5.0, -5.0, 5.0, 5.0],
//!   "shots": [
//!     {"x_mm": 0.1, "y_mm": -1.2, "z_mm": 0.0, "tilt_x_rad": 0.05, "tilt_y_rad": 0.0, "duty_pct": 42.0}
//!   ]
//! }
//! ```
//!
//! Shots ([`rats_engine::model::shot::Shot`]) are in the planner's tissue frame (SPEC §1): the aim point on the surface, the
//! tilts of SPEC §2 and the duty cycle of Table I. `scenario` and `seed` (optional) name
//! the scene a simulated rig builds; `bounds_mm` (optional, `[xmin, ymin, xmax, ymax]`)
//! is the lateral field the shots must stay inside. Every shot is checked when the file
//! is read, before anything moves: finite numbers, `duty_pct` in [0, 100], the total
//! tilt `acos(cos tx · cos ty)` ([`Shot::tilt_rad`]) within
//! [`rats_engine::model::shot::TILT_MAX_RAD`] (SPEC §2's 10°, not 10° per axis), `|z_mm|` ≤ 50
//! and x, y inside `bounds_mm` ([`check_shot`], which the executor also applies to the
//! closed loop's shots).

use crate::error::{HwError, Result};
use rats_engine::model::shot::Shot;
use serde::{Deserialize, Serialize};
use std::path::Path;

use rats_engine::model::shot::TILT_MAX_RAD;

/// Most shots a plan may hold: 100 000, the most a run may fire (`run.max_shots`). A plan
/// is executed shot by shot at seconds a shot; more is a mistaken or hostile file.
pub const MAX_PLAN_SHOTS: usize = 100_000;

/// Largest plan file read: 64 MiB. `rats plan --out` writes ~150 bytes a shot (pretty
/// JSON), so [`MAX_PLAN_SHOTS`] shots are ~15 MB; a larger file is refused before it is
/// read (a JSON array of 10^8 shots would be gigabytes).
pub const MAX_PLAN_BYTES: u64 = 64 << 20;

/// The first field of a shot that no plan may hold: `(field, value, reason)`.
fn shot_fault(s: &Shot) -> std::result::Result<(), (&'static str, String, String)> {
    for (name, v) in [
        ("x_mm", s.x_mm),
        ("y_mm", s.y_mm),
        ("z_mm", s.z_mm),
        ("tilt_x_rad", s.tilt_x_rad),
        ("tilt_y_rad", s.tilt_y_rad),
        ("duty_pct", s.duty_pct),
    ] {
        if !v.is_finite() {
            return Err((name, v.to_string(), "must be a finite number".into()));
        }
    }
    if !(0.0..=100.0).contains(&s.duty_pct) {
        return Err(("duty_pct", s.duty_pct.to_string(), "must be in [0, 100]".into()));
    }
    let t = s.tilt_rad();
    if t > TILT_MAX_RAD + 1e-9 {
        return Err((
            "tilt_x_rad",
            format!("{} (tilt_y_rad {})", s.tilt_x_rad, s.tilt_y_rad),
            format!(
                "the total tilt acos(cos tx · cos ty) = {:.3}° exceeds the 10° limit (SPEC §2: the angle between the beam and the vertical, not per axis)",
                t.to_degrees()
            ),
        ));
    }
    if s.z_mm.abs() > 50.0 {
        return Err((
            "z_mm",
            s.z_mm.to_string(),
            "must be within ±50 mm of the tissue frame origin".into(),
        ));
    }
    Ok(())
}

/// Checks one shot as [`Plan::validate`] checks each (finite, duty in [0, 100], total
/// tilt ≤ 10°, |z| ≤ 50 mm); `what` names it in the error.
pub fn check_shot(s: &Shot, what: &str) -> Result<()> {
    shot_fault(s).map_err(|(field, value, reason)| HwError::Refused(format!("{what}: {field} = {value}: {reason}")))
}

/// What constraint a plan was planned against.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Planned {
    /// The nominal constraint: the plant's errors are not allowed for. Executing such a
    /// plan open-loop needs `rats execute --open-loop`.
    Nominal,
    /// The worst-case constraint against the plant (`[constraint] plant_allowance`,
    /// `rats_engine::plan::allowance::worst_case_constraint`), as the closed loop plans.
    PlantAllowance,
}

/// A plan file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Always `"rats-plan"`.
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// Always `"tissue"`.
    pub frame: String,
    /// The scenario the plan was made for (simulated rigs build its scene).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<String>,
    /// The seed the plan was made with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Lateral bounds `[xmin, ymin, xmax, ymax]` (mm) the shots must lie in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bounds_mm: Option<[f64; 4]>,
    /// The constraint the plan was made against; absent (a hand-written or older file)
    /// counts as [`Planned::Nominal`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned_against: Option<Planned>,
    /// The shots, in execution order.
    pub shots: Vec<Shot>,
}

impl Plan {
    /// A version-1 plan.
    pub fn new(scenario: Option<String>, seed: Option<u64>, bounds_mm: Option<[f64; 4]>, shots: Vec<Shot>) -> Self {
        Plan {
            format: "rats-plan".into(),
            version: 1,
            frame: "tissue".into(),
            scenario,
            seed,
            bounds_mm,
            planned_against: None,
            shots,
        }
    }

    /// Parses and validates plan text; `source` names the file in errors. Text longer than
    /// [`MAX_PLAN_BYTES`] is refused before it is parsed.
    pub fn from_json(text: &str, source: &str) -> Result<Self> {
        if text.len() as u64 > MAX_PLAN_BYTES {
            return Err(HwError::InvalidFile {
                path: source.into(),
                field: "(file)".into(),
                value: format!("{} bytes", text.len()),
                reason: format!("a plan file may be at most {MAX_PLAN_BYTES} bytes"),
            });
        }
        let p: Plan = serde_json::from_str(text).map_err(|e| HwError::InvalidFile {
            path: source.into(),
            field: "(json)".into(),
            value: String::new(),
            reason: e.to_string(),
        })?;
        p.validate(source)?;
        Ok(p)
    }

    /// Reads and validates a plan file (within [`MAX_PLAN_BYTES`]).
    pub fn load(path: &Path) -> Result<Self> {
        let text = rats_engine::input::read_text(path, MAX_PLAN_BYTES, "a plan file")?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Writes the plan as pretty JSON.
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("plain data serialises");
        std::fs::write(path, text + "\n").map_err(|e| HwError::io("plan file", path.display().to_string(), e))
    }

    /// Checks every field (see the module doc).
    pub fn validate(&self, source: &str) -> Result<()> {
        let bad = |field: String, value: String, reason: &str| HwError::InvalidFile {
            path: source.into(),
            field,
            value,
            reason: reason.into(),
        };
        if self.format != "rats-plan" {
            return Err(bad(
                "format".into(),
                format!("{:?}", self.format),
                "must be \"rats-plan\"",
            ));
        }
        if self.version != 1 {
            return Err(bad(
                "version".into(),
                self.version.to_string(),
                "only version 1 is known",
            ));
        }
        if self.frame != "tissue" {
            return Err(bad("frame".into(), format!("{:?}", self.frame), "must be \"tissue\""));
        }
        if self.shots.len() > MAX_PLAN_SHOTS {
            return Err(bad(
                "shots".into(),
                format!("{} shots", self.shots.len()),
                &format!("a plan may hold at most {MAX_PLAN_SHOTS} shots"),
            ));
        }
        if let Some(b) = self.bounds_mm {
            if b.iter().any(|v| !v.is_finite()) || b[0] >= b[2] || b[1] >= b[3] {
                return Err(bad(
                    "bounds_mm".into(),
                    format!("{b:?}"),
                    "must be finite [xmin, ymin, xmax, ymax] with min < max",
                ));
            }
        }
        for (i, s) in self.shots.iter().enumerate() {
            let f = |name: &str| format!("shots[{i}].{name}");
            if let Err((name, value, reason)) = shot_fault(s) {
                return Err(bad(f(name), value, &reason));
            }
            if let Some(b) = self.bounds_mm {
                if s.x_mm < b[0] || s.x_mm > b[2] {
                    return Err(bad(
                        f("x_mm"),
                        s.x_mm.to_string(),
                        &format!("outside bounds_mm x range [{}, {}]", b[0], b[2]),
                    ));
                }
                if s.y_mm < b[1] || s.y_mm > b[3] {
                    return Err(bad(
                        f("y_mm"),
                        s.y_mm.to_string(),
                        &format!("outside bounds_mm y range [{}, {}]", b[1], b[3]),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Whether the plan was made against the plant allowance (see [`Planned`]).
    pub fn robust(&self) -> bool {
        self.planned_against == Some(Planned::PlantAllowance)
    }

    /// A stable fingerprint of the shots (FNV-1a of the JSON), to tie a resumed log to its plan.
    pub fn fingerprint(&self) -> String {
        let text = serde_json::to_string(&self.shots).expect("plain data serialises");
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        format!("{h:016x}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shot() -> Shot {
        Shot {
            x_mm: 0.5,
            y_mm: -0.5,
            z_mm: 0.0,
            tilt_x_rad: 0.1,
            tilt_y_rad: 0.0,
            duty_pct: 40.0,
        }
    }

    #[test]
    fn plan_round_trips_and_bad_plans_name_file_field_value() {
        let p = Plan::new(
            Some("square_well".into()),
            Some(1),
            Some([-5.0, -5.0, 5.0, 5.0]),
            vec![shot(); 3],
        );
        let text = serde_json::to_string(&p).unwrap();
        assert_eq!(Plan::from_json(&text, "p.json").unwrap(), p);
        let cases = [
            (text.replace("\"seed\"", "\"sead\""), "sead"),
            (text.replacen("40.0", "140.0", 1), "shots[0].duty_pct"),
            (
                text.replacen("\"tilt_x_rad\":0.1", "\"tilt_x_rad\":0.5", 1),
                "shots[0].tilt_x_rad",
            ),
            // 0.15 rad on each axis is within 10° per axis but 12.1° in total.
            (
                text.replacen(
                    "\"tilt_x_rad\":0.1,\"tilt_y_rad\":0.0",
                    "\"tilt_x_rad\":0.15,\"tilt_y_rad\":0.15",
                    1,
                ),
                "total tilt",
            ),
            (text.replacen("\"x_mm\":0.5", "\"x_mm\":7.5", 1), "shots[0].x_mm"),
            (text.replace("\"version\":1", "\"version\":2"), "version"),
            (
                text.replacen("\"duty_pct\":40.0}", "\"duty_pct\":40.0,\"power\":3}", 1),
                "power",
            ),
        ];
        for (t, want) in cases {
            let e = Plan::from_json(&t, "p.json").unwrap_err().to_string();
            assert!(e.contains("p.json") && e.contains(want), "{want}: {e}");
        }
        let mut nan = p.clone();
        nan.shots[2].y_mm = f64::NAN;
        let e = nan.validate("p.json").unwrap_err().to_string();
        assert!(e.contains("shots[2].y_mm") && e.contains("NaN"), "{e}");
    }
}
