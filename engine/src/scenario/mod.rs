//! Scenario files (TOML). Every field is documented in `scenarios/README.md`; unknown
//! fields and bad values are errors that name the file, the field and the value.

mod spec;
mod validate;

pub use spec::*;

use crate::error::{EngineError, Result};
use crate::model::heightfield::{Grid, Heightfield};
use crate::model::lti::{Laser, LtiParams};
use crate::model::scene::{self, Scene, Structure};
use crate::rng::rng_for;
use parry3d::math::Vector;
use parry3d::shape::TriMesh;
use std::path::{Path, PathBuf};

/// Built-in scenarios, embedded in the binary: `(name, TOML text)`. A scenario argument
/// that is not a file is looked up here by name ([`Scenario::resolve`]).
pub const BUILTIN: [(&str, &str); 5] = [
    ("square_well", include_str!("../../../scenarios/square_well.toml")),
    (
        "subsurface_sphere",
        include_str!("../../../scenarios/subsurface_sphere.toml"),
    ),
    ("ex_vivo_4x4", include_str!("../../../scenarios/ex_vivo_4x4.toml")),
    ("small_well", include_str!("../../../scenarios/small_well.toml")),
    ("wide_lesion", include_str!("../../../scenarios/wide_lesion.toml")),
];

/// Largest OBJ file a `[[structures]]` mesh may be: 256 MiB (a few million triangles). A
/// critical structure segmented from a scan is tens of thousands of triangles.
pub const MAX_MESH_OBJ_BYTES: u64 = 256 << 20;

/// A parsed, validated scenario.
#[derive(Clone, Debug)]
pub struct Scenario {
    /// The file contents.
    pub file: ScenarioFile,
    /// Where it came from (path, or `<embedded NAME>`), for messages.
    pub source: String,
    /// Folder that relative paths in the file resolve against.
    pub base_dir: PathBuf,
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn from_path(path: &Path) -> Result<Self> {
        let text = crate::input::read_text(path, crate::input::MAX_CONFIG_BYTES, "a scenario file")?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_toml(&text, &path.display().to_string(), base)
    }

    /// The scenario a user named: a TOML file if `arg` is a path that exists, else one of
    /// the [`BUILTIN`] scenarios by name. The one place "file or built-in" is decided.
    pub fn resolve(arg: &str) -> Result<Self> {
        Self::resolve_with(arg, &[])
    }

    /// [`Scenario::resolve`] with dotted-field overrides applied before validation
    /// (`("planner.nodes", 4000)`): see [`ScenarioSource::build`].
    pub fn resolve_with(arg: &str, overrides: &[Override]) -> Result<Self> {
        ScenarioSource::resolve(arg)?.build(overrides)
    }

    /// One of the [`BUILTIN`] scenarios by name.
    pub fn builtin(name: &str) -> Option<Result<Self>> {
        ScenarioSource::builtin(name).map(|s| s.build(&[]))
    }

    /// Parses and validates TOML text; `source` names it in errors.
    pub fn from_toml(text: &str, source: &str, base_dir: PathBuf) -> Result<Self> {
        let parse_err = |e: &dyn std::fmt::Display| EngineError::ParseScenario {
            path: source.into(),
            message: e.to_string().trim_end().to_string(),
        };
        // A `[planner] preset` is expanded on the document first; every other file is
        // parsed straight into the schema (whose errors name the field, e.g. an integer
        // beyond TOML's i64 range).
        let with_preset = toml::from_str::<toml::Table>(text)
            .ok()
            .filter(|d| d.get("planner").and_then(|p| p.get("preset")).is_some());
        let file: ScenarioFile = match with_preset {
            Some(mut doc) => {
                expand_planner_preset(&mut doc).map_err(|(value, reason)| EngineError::InvalidField {
                    path: source.into(),
                    field: "planner.preset".into(),
                    value,
                    reason,
                })?;
                doc.try_into().map_err(|e| parse_err(&e))?
            }
            None => toml::from_str(text).map_err(|e| parse_err(&e))?,
        };
        let s = Scenario {
            file,
            source: source.into(),
            base_dir,
        };
        s.validate()?;
        Ok(s)
    }

    fn invalid(&self, field: &str, value: impl std::fmt::Display, reason: &str) -> EngineError {
        EngineError::InvalidField {
            path: self.source.clone(),
            field: field.into(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }

    /// The laser.
    pub fn laser(&self) -> Laser {
        let l = &self.file.laser;
        Laser {
            lti: LtiParams {
                a_mm_per_j: l.a_mm_per_j,
                sigma_mm: l.sigma_mm,
                p: l.p,
                phi_j: l.phi_j,
                e_max_j: l.e_max_j,
                width_exp: l.width_exp,
            },
            exposure_s: l.exposure_s,
            incidence: false,
        }
    }

    /// The laser as a one-tree plan models it (`rats plan`): the scenario's crater model,
    /// with the incidence loss where `[rig_model] incidence` says (as the closed loop's
    /// planner has it).
    pub fn planner_laser(&self) -> Laser {
        Laser {
            incidence: self.file.rig_model.incidence,
            ..self.laser()
        }
    }

    /// The grid.
    pub fn grid(&self) -> Grid {
        let g = &self.file.grid;
        let nx = (g.size_mm[0] / g.spacing_mm).round() as usize;
        let ny = (g.size_mm[1] / g.spacing_mm).round() as usize;
        Grid::centered(nx, ny, g.spacing_mm, g.center_mm)
    }

    /// Builds the scene. Geometry randomness comes from `geometry_seed`, or `seed` when
    /// the file sets none.
    pub fn build_scene(&self, seed: u64) -> Result<Scene> {
        let f = &self.file;
        let gseed = f.geometry_seed.unwrap_or(seed);
        let grid = self.grid();
        let z0 = match f.surface {
            SurfaceSpec::Flat => Heightfield::flat(grid, 0.0),
            SurfaceSpec::Uneven {
                amplitude_mm,
                correlation_mm,
            } => scene::uneven_surface(grid, amplitude_mm, correlation_mm, &mut rng_for(gseed, "surface", 0)),
        };
        let (target, outline) = self.objective_on(&z0, gseed);
        let structures = self.structures(&z0)?;
        let constraint = scene::constraint_from_structures(&grid, &structures, f.constraint.margin_mm);
        let roi = self.roi_on(&z0, &target, &constraint);
        let sc = Scene::new(z0, target, constraint, roi, outline);
        let bad = sc.initial_violations();
        if bad > 0 {
            return Err(self.invalid("structures", format!("{} structure(s)", structures.len()), &format!("the initial surface already lies below the constraint (structure top + constraint.margin_mm) at {bad} cells: a structure pokes through the surface")));
        }
        if sc.roi_cells() == 0 {
            return Err(self.invalid(
                "objective",
                "(empty)",
                "the objective removes nothing on this grid (is it inside grid.size_mm?)",
            ));
        }
        let removed: f64 = sc.z0.z_mm.iter().zip(&sc.target).map(|(z, t)| (z - t) as f64).sum();
        if removed <= 0.0 {
            return Err(self.invalid(
                "objective",
                "(empty)",
                "nothing is left to remove once the objective is raised to the constraint",
            ));
        }
        Ok(sc)
    }

    /// The objective (before it is raised to any constraint) and its outline on the
    /// initial surface `z0`; `gseed` is the geometry seed.
    pub fn objective_on(&self, z0: &Heightfield, gseed: u64) -> (Vec<f32>, Vec<[f64; 2]>) {
        match &self.file.objective {
            ObjectiveSpec::RectWell {
                center_mm,
                size_mm,
                depth_mm,
            } => {
                let (cx, cy, hx, hy) = (center_mm[0], center_mm[1], size_mm[0] / 2.0, size_mm[1] / 2.0);
                let outline = vec![
                    [cx - hx, cy - hy],
                    [cx + hx, cy - hy],
                    [cx + hx, cy + hy],
                    [cx - hx, cy + hy],
                ];
                (scene::rect_well(z0, *center_mm, *size_mm, *depth_mm), outline)
            }
            ObjectiveSpec::SplineTumour {
                center_mm,
                mean_radius_mm,
                jitter,
                knots,
                depth_mm,
            } => {
                let poly = scene::spline_outline(
                    *center_mm,
                    *mean_radius_mm,
                    *jitter,
                    *knots,
                    &mut rng_for(gseed, "tumour", 0),
                );
                (scene::polygon_target(z0, &poly, *depth_mm), poly)
            }
        }
    }

    /// The geometry seed of a run with `seed`.
    pub fn geometry_seed(&self, seed: u64) -> u64 {
        self.file.geometry_seed.unwrap_or(seed)
    }

    /// The true critical structures, placed on the initial surface `z0`.
    pub fn structures(&self, z0: &Heightfield) -> Result<Vec<Structure>> {
        self.file
            .structures
            .iter()
            .enumerate()
            .map(|(k, s)| self.structure(k, s, z0))
            .collect()
    }

    /// The region of interest over initial surface `z0` with objective `target` and
    /// constraint `constraint`: `[roi] rect_mm`, or the footprint of the objective (raised
    /// to the constraint) dilated by `[roi] margin_mm`.
    pub fn roi_on(&self, z0: &Heightfield, target: &[f32], constraint: &[f32]) -> Vec<f32> {
        match self.file.roi.rect_mm {
            Some(r) => scene::roi_rect(&z0.grid, r),
            None => {
                let mut t = target.to_vec();
                for ((t, &c), &z) in t.iter_mut().zip(constraint).zip(&z0.z_mm) {
                    *t = t.max(c).min(z);
                }
                scene::roi_from_objective(z0, &t, self.file.roi.margin_mm)
            }
        }
    }

    /// The constraint of the scenario's structures as the file declares them, placed on the
    /// surface `z0` (a `top_below_surface_mm` is measured from `z0`): on a scan, the
    /// preoperative plan registered to what the rig sees, not to the true tissue.
    pub fn constraint_on(&self, z0: &Heightfield) -> Result<Vec<f32>> {
        let structures = self.structures(z0)?;
        Ok(scene::constraint_from_structures(
            &z0.grid,
            &structures,
            self.file.constraint.margin_mm,
        ))
    }

    fn structure(&self, k: usize, s: &StructureSpec, z0: &Heightfield) -> Result<Structure> {
        match s {
            StructureSpec::Sphere {
                center_mm,
                radius_mm,
                top_below_surface_mm,
            } => {
                let c = if let Some(depth) = top_below_surface_mm {
                    let top = z0.sample(center_mm[0], center_mm[1]) as f64 - depth;
                    [center_mm[0], center_mm[1], top - radius_mm]
                } else {
                    [center_mm[0], center_mm[1], center_mm[2]]
                };
                Ok(Structure::Sphere {
                    center_mm: c,
                    radius_mm: *radius_mm,
                })
            }
            StructureSpec::Mesh {
                path,
                scale,
                translate_mm,
            } => {
                let full = self.base_dir.join(path);
                let field = format!("structures[{k}].path");
                let opts = tobj::LoadOptions {
                    triangulate: true,
                    single_index: true,
                    ..Default::default()
                };
                // Read within the ceiling first; materials are not used.
                let bytes = crate::input::read_bytes(&full, MAX_MESH_OBJ_BYTES, "a mesh (OBJ) file")
                    .map_err(|e| self.invalid(&field, full.display(), &format!("cannot load OBJ: {e}")))?;
                let (models, _) = tobj::load_obj_buf(&mut &bytes[..], &opts, |_| Err(tobj::LoadError::OpenFileFailed))
                    .map_err(|e| self.invalid(&field, full.display(), &format!("cannot load OBJ: {e}")))?;
                let (mut verts, mut idx) = (Vec::new(), Vec::new());
                for m in models {
                    let base = verts.len() as u32;
                    for p in m.mesh.positions.chunks(3) {
                        let v = [
                            p[0] as f64 * scale + translate_mm[0],
                            p[1] as f64 * scale + translate_mm[1],
                            p[2] as f64 * scale + translate_mm[2],
                        ];
                        verts.push(Vector::new(v[0] as f32, v[1] as f32, v[2] as f32));
                    }
                    for t in m.mesh.indices.chunks(3) {
                        idx.push([base + t[0], base + t[1], base + t[2]]);
                    }
                }
                if idx.is_empty() {
                    return Err(self.invalid(&field, full.display(), "the OBJ file holds no triangles"));
                }
                let mesh = TriMesh::new(verts, idx)
                    .map_err(|e| self.invalid(&field, full.display(), &format!("bad mesh: {e:?}")))?;
                Ok(Structure::Mesh {
                    name: full.display().to_string(),
                    mesh: Box::new(mesh),
                })
            }
        }
    }
}

/// One dotted-field override of a scenario: the field's path (`planner.nodes`,
/// `plant.debris_loss_per_shot`) and the TOML value it takes.
pub type Override = (String, toml::Value);

/// A scenario's TOML text before it is parsed: where it came from and the folder its
/// relative paths resolve against. Sweeps and the Python package build many scenarios
/// from one source with different [`Override`]s.
#[derive(Clone, Debug)]
pub struct ScenarioSource {
    /// The TOML text.
    pub text: String,
    /// Where it came from (path, or `<embedded NAME>`), for messages.
    pub source: String,
    /// Folder that relative paths in the file resolve against.
    pub base_dir: PathBuf,
}

impl ScenarioSource {
    /// A scenario file.
    pub fn read(path: &Path) -> Result<Self> {
        Ok(ScenarioSource {
            text: crate::input::read_text(path, crate::input::MAX_CONFIG_BYTES, "a scenario file")?,
            source: path.display().to_string(),
            base_dir: path.parent().map(Path::to_path_buf).unwrap_or_default(),
        })
    }

    /// One of the [`BUILTIN`] scenarios by name.
    pub fn builtin(name: &str) -> Option<Self> {
        BUILTIN
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(n, text)| ScenarioSource {
                text: text.to_string(),
                source: format!("<embedded {n}>"),
                base_dir: PathBuf::from("scenarios"),
            })
    }

    /// A file if `arg` is a path that exists, else a built-in by name.
    pub fn resolve(arg: &str) -> Result<Self> {
        let path = Path::new(arg);
        if path.exists() {
            return Self::read(path);
        }
        Self::builtin(arg).ok_or_else(|| EngineError::UnknownScenario {
            name: arg.into(),
            builtins: BUILTIN.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
        })
    }

    /// Parses the text with `overrides` set (each dotted path replaces or adds that
    /// field), then validates. Errors name the source, the overrides, the field and the
    /// value: an override the schema refuses (unknown field, wrong type) is reported as
    /// [`EngineError::InvalidField`] of that override.
    pub fn build(&self, overrides: &[Override]) -> Result<Scenario> {
        if overrides.is_empty() {
            return Scenario::from_toml(&self.text, &self.source, self.base_dir.clone());
        }
        let label = overrides
            .iter()
            .map(|(k, v)| format!("{k} = {v}"))
            .collect::<Vec<_>>()
            .join(", ");
        let source = format!("{} with {label}", self.source);
        let parse = |text: &str, overrides: &[Override]| -> Result<Scenario> {
            let mut doc: toml::Table = toml::from_str(text).map_err(|e| EngineError::ParseScenario {
                path: self.source.clone(),
                message: e.to_string().trim_end().to_string(),
            })?;
            for (field, v) in overrides {
                set_field(&mut doc, field, v.clone()).map_err(|reason| EngineError::InvalidField {
                    path: source.clone(),
                    field: field.clone(),
                    value: v.to_string(),
                    reason,
                })?;
            }
            let text = toml::to_string(&doc).map_err(|e| EngineError::ParseScenario {
                path: source.clone(),
                message: e.to_string(),
            })?;
            Scenario::from_toml(&text, &source, self.base_dir.clone())
        };
        match parse(&self.text, overrides) {
            // The schema refused the overridden document: name the override it refused.
            Err(EngineError::ParseScenario { path, message }) if path == source => {
                let culprit = overrides.iter().find(|o| {
                    matches!(
                        parse(&self.text, std::slice::from_ref(*o)),
                        Err(EngineError::ParseScenario { .. })
                    )
                });
                Err(match culprit {
                    Some((field, v)) => EngineError::InvalidField {
                        path,
                        field: field.clone(),
                        value: v.to_string(),
                        reason: message,
                    },
                    None => EngineError::ParseScenario { path, message },
                })
            }
            r => r,
        }
    }
}

/// Replaces `[planner] preset = NAME` by the preset's fields, under the fields the table
/// sets itself ([`PlannerParams::preset`]); the error is `(value, reason)`.
fn expand_planner_preset(doc: &mut toml::Table) -> std::result::Result<(), (String, String)> {
    let Some(toml::Value::Table(planner)) = doc.get_mut("planner") else {
        return Ok(());
    };
    let Some(v) = planner.remove("preset") else {
        return Ok(());
    };
    let known = crate::plan::PRESETS.join(", ");
    let name = v
        .as_str()
        .ok_or_else(|| (v.to_string(), format!("must be a string, one of {known}")))?;
    let params = crate::plan::PlannerParams::preset(name)
        .ok_or_else(|| (format!("{name:?}"), format!("unknown preset; known: {known}")))?;
    let mut merged = toml::Table::try_from(&params).map_err(|e| (name.to_string(), e.to_string()))?;
    merged.extend(std::mem::take(planner));
    *planner = merged;
    Ok(())
}

/// Sets the field at dotted path `dotted` of a TOML document, creating tables on the way;
/// the error says which part of the path is not a table.
pub fn set_field(doc: &mut toml::Table, dotted: &str, value: toml::Value) -> std::result::Result<(), String> {
    let parts: Vec<&str> = dotted.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err("a field path is names joined by dots, e.g. planner.nodes".into());
    }
    let mut table = doc;
    for p in &parts[..parts.len() - 1] {
        let entry = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry.as_table_mut().ok_or_else(|| format!("`{p}` is not a table"))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// A small, quick scenario for tests: a 3 × 2.5 × 1.5 mm well on a 6 × 6 mm uneven patch,
/// with `extra` TOML appended.
#[cfg(test)]
pub(crate) fn test_scenario(extra: &str) -> Scenario {
    let text = format!(
        "name = \"small\"\n[grid]\nsize_mm = [6.0, 6.0]\n[surface]\nkind = \"uneven\"\namplitude_mm = 0.05\ncorrelation_mm = 1.0\n\
         [objective]\nkind = \"rect_well\"\nsize_mm = [3.0, 2.5]\ndepth_mm = 1.5\n{extra}"
    );
    Scenario::from_toml(&text, "small.toml", ".".into()).unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::PlannerParams;

    #[test]
    fn the_vessel_mesh_scenario_protects_the_tube_and_nothing_beside_it() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/vessel_mesh.toml");
        let sc = Scenario::from_path(&path).unwrap();
        let scene = sc.build_scene(1).unwrap();
        let g = *scene.grid();
        let at = |x: f64, y: f64| {
            let i = g.index(
                ((x - g.origin_mm[0]) / g.spacing_mm).round() as usize,
                ((y - g.origin_mm[1]) / g.spacing_mm).round() as usize,
            );
            scene.constraint[i]
        };
        // The tube's top at x = 0 lies at z = -0.6 (axis at y = 0.3), plus the 0.2 mm margin.
        assert!((at(0.0, 0.3) + 0.4).abs() < 0.02, "{}", at(0.0, 0.3));
        assert_eq!(at(0.0, -2.5), f32::NEG_INFINITY, "2.8 mm beside the axis");
        let protected = scene.constraint.iter().filter(|c| c.is_finite()).count();
        // About 0.8 mm wide along the 8 mm grid: 640 cells of 0.01 mm².
        assert!((500..800).contains(&protected), "{protected} cells");
    }

    const MIN: &str = r#"
name = "t"
[grid]
size_mm = [6.0, 6.0]
[objective]
kind = "rect_well"
size_mm = [2.0, 2.0]
depth_mm = 1.0
"#;

    #[test]
    fn builtins_parse_and_build() {
        for (name, _) in BUILTIN {
            let s = Scenario::builtin(name)
                .unwrap()
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let sc = s.build_scene(1).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(sc.roi_cells() > 0);
        }
    }

    #[test]
    fn a_planner_preset_sets_its_fields_and_fields_beside_it_win() {
        let parse =
            |planner: &str| Scenario::from_toml(&format!("{MIN}\n[planner]\n{planner}\n"), "t.toml", PathBuf::new());
        let r = parse("preset = \"reference\"").unwrap();
        assert_eq!(r.file.planner, PlannerParams::preset("reference").unwrap());
        assert!(r.file.planner.robust_samples == 1 && r.file.planner.max_shot_depth_mm == 0.0);
        let r = parse("preset = \"reference\"\nnodes = 3000").unwrap();
        assert_eq!(r.file.planner.nodes, 3000);
        assert_eq!(r.file.planner.max_evaluations_factor, 1);
        assert_eq!(
            parse("preset = \"default\"").unwrap().file.planner,
            PlannerParams::default()
        );
        let e = parse("preset = \"fast\"").unwrap_err().to_string();
        assert!(
            e.contains("t.toml") && e.contains("planner.preset") && e.contains("fast") && e.contains("reference"),
            "{e}"
        );
        let e = parse("preset = 3").unwrap_err().to_string();
        assert!(e.contains("planner.preset") && e.contains("string"), "{e}");
    }

    #[test]
    fn unknown_field_names_file_and_field() {
        let text = format!("{MIN}\n[planner]\nnodez = 5\n");
        let e = Scenario::from_toml(&text, "bad.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml") && e.contains("nodez"), "{e}");
    }

    #[test]
    fn unknown_field_inside_a_tagged_table_is_rejected() {
        let text = MIN.replace("depth_mm = 1.0", "depth_mm = 1.0\ndepht = 2");
        let e = Scenario::from_toml(&text, "bad.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("depht"), "{e}");
    }

    #[test]
    fn bad_value_names_field_and_value() {
        let text = MIN.replace("depth_mm = 1.0", "depth_mm = -1.5");
        let e = Scenario::from_toml(&text, "bad.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bad.toml") && e.contains("objective.depth_mm") && e.contains("-1.5"),
            "{e}"
        );
        let text = format!("{MIN}\n[planner]\ntilt_max_deg = 25.0\n");
        let e = Scenario::from_toml(&text, "bad.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("planner.tilt_max_deg") && e.contains("25"), "{e}");
        let cases = [
            ("run", "calibration_forgetting", ["0.0", "1.5", "nan"], "(0, 1]"),
            ("run", "rescan_below_accepted_share", ["-0.1", "1.5", "nan"], "[0, 1]"),
            ("laser", "width_exp", ["1.5", "-2.0", "nan"], "[-1, 1]"),
        ];
        for (table, field, values, range) in cases {
            for v in values {
                let text = format!("{MIN}\n[{table}]\n{field} = {v}\n");
                let e = Scenario::from_toml(&text, "bad.toml", ".".into())
                    .unwrap_err()
                    .to_string();
                assert!(e.contains(&format!("{table}.{field}")) && e.contains(range), "{e}");
            }
        }
    }

    #[test]
    fn sizes_that_would_fail_an_allocation_mid_run_are_refused() {
        for (line, field) in [
            ("[planner]\nnodes = 1000000000000", "planner.nodes"),
            ("[planner]\nnodes = 2000000\nstall_growth = 4", "planner.stall_growth"),
            ("[planner]\nstall_growth = 18446744073709551615", "planner.stall_growth"),
            ("[planner]\nbatch = 100000000", "planner.batch"),
            ("[planner]\ntilt_steps = 1000000", "planner.tilt_steps"),
            ("[planner]\nenergy_steps = 1000000000", "planner.energy_steps"),
            (
                "[planner]\nmax_evaluations_factor = 1000000000",
                "planner.max_evaluations_factor",
            ),
        ] {
            let text = format!("{MIN}\n{line}\n");
            let e = Scenario::from_toml(&text, "big.toml", ".".into())
                .unwrap_err()
                .to_string();
            assert!(e.contains("big.toml") && e.contains(field), "{line}: {e}");
        }
        let text = "name = \"t\"\n[grid]\nsize_mm = [6.0, 6.0]\n[objective]\nkind = \"spline_tumour\"\nmean_radius_mm = 1.0\nknots = 1000000000\ndepth_mm = 1.0\n";
        let e = Scenario::from_toml(text, "k.toml", ".".into()).unwrap_err().to_string();
        assert!(e.contains("objective.knots") && e.contains("1000000000"), "{e}");
    }

    #[test]
    fn the_plant_allowance_is_off_only_where_the_loop_learns_unless_the_scenario_says() {
        let unset = test_scenario("").file.constraint;
        assert_eq!(unset.plant_allowance, None);
        assert!(!unset.allowance(true) && unset.allowance(false));
        for v in [true, false] {
            let set = test_scenario(&format!("[constraint]\nplant_allowance = {v}\n"))
                .file
                .constraint;
            assert_eq!((set.allowance(true), set.allowance(false)), (v, v));
        }
    }

    #[test]
    fn wrong_type_and_malformed_toml_are_errors() {
        let text = MIN.replace("depth_mm = 1.0", "depth_mm = \"deep\"");
        let e = Scenario::from_toml(&text, "bad.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml") && e.contains("deep"), "{e}");
        let e = Scenario::from_toml("name = \n[grid", "broken.toml", ".".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("broken.toml"), "{e}");
    }

    #[test]
    fn mesh_structure_loads_from_obj_relative_to_the_scenario() {
        let dir = std::env::temp_dir().join(format!("rats-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // A 1 mm cube centred 1.5 mm below the surface: top at z = -1.0.
        let obj = "v -0.5 -0.5 -2\nv 0.5 -0.5 -2\nv 0.5 0.5 -2\nv -0.5 0.5 -2\nv -0.5 -0.5 -1\nv 0.5 -0.5 -1\nv 0.5 0.5 -1\nv -0.5 0.5 -1\n\
                   f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n";
        std::fs::write(dir.join("cube.obj"), obj).unwrap();
        let text = format!("{MIN}\n[[structures]]\nkind = \"mesh\"\npath = \"cube.obj\"\n");
        std::fs::write(dir.join("s.toml"), &text).unwrap();
        let s = Scenario::from_path(&dir.join("s.toml")).unwrap();
        let sc = s.build_scene(1).unwrap();
        let g = sc.grid();
        let c = sc.constraint[g.index(g.nx / 2, g.ny / 2)];
        assert!((c - (-1.0 + 0.2)).abs() < 1e-5, "{c}");
        assert!(
            (sc.target[g.index(g.nx / 2, g.ny / 2)] - c).abs() < 1e-6,
            "objective raised to the constraint"
        );
        let missing = text.replace("cube.obj", "nope.obj");
        std::fs::write(dir.join("m.toml"), &missing).unwrap();
        let e = Scenario::from_path(&dir.join("m.toml"))
            .unwrap()
            .build_scene(1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("structures[0].path") && e.contains("nope.obj"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn structure_through_the_surface_is_an_error() {
        let text = format!("{MIN}\n[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.0, 0.0, -0.5]\nradius_mm = 1.0\n");
        let s = Scenario::from_toml(&text, "s.toml", ".".into()).unwrap();
        let e = s.build_scene(1).unwrap_err().to_string();
        assert!(e.contains("pokes through"), "{e}");
    }
}
