//! The planning frame: what the planner plans on, never the truth.
//!
//! The objective is laid on the first scan's surface and the ROI drawn around it; the
//! constraint is segmented from that scan (an OCT volume) or, where the scan is a surface
//! only, made of the scenario's structures as declared, placed on the scanned surface (a
//! preoperative plan registered to the scan). All of it lives in the first scan's frame
//! and is moved into the estimated truth frame whenever the planner's scene is made.
//!
//! Later OCT scans are segmented too (`scan.resegment`): where a structure is seen in two
//! scans its constraint is the lower of their upper bounds (a flank hidden under thick
//! tissue in the first scan shows once the tissue above it is cut); where only one scan
//! sees it, that one.

use super::belief::Belief;
use super::config::LoopConfig;
use crate::closed_loop::selfcal::SelfCal;
use crate::closed_loop::world::{LoopEvent, Scan};
use crate::error::Result;
use crate::model::heightfield::Heightfield;
use crate::model::scene::Scene;
use crate::plan::allowance::worst_case_constraint;
use crate::scenario::Scenario;
use crate::see::frame;

/// One later scan's segmented constraint, in that scan's frame.
#[derive(Clone, Debug)]
struct Segmentation {
    /// The scan's index (0: the first scan).
    scan: usize,
    /// The constraint (`-inf` where none).
    constraint: Vec<f32>,
    /// The segmentation's allowance for its own error (mm).
    allowance_mm: f64,
}

/// The objective, ROI and constraints the planner plans on, in the first scan's frame.
#[derive(Clone, Debug)]
pub struct PlanningFrame {
    /// The first scan's surface.
    z0: Heightfield,
    /// The objective laid on it.
    target: Vec<f32>,
    /// The objective's outline (mm).
    outline: Vec<[f64; 2]>,
    /// The ROI drawn around it.
    roi: Vec<f32>,
    /// The first scan's constraint and its segmentation allowance.
    first: Segmentation,
    /// Later scans' segmentations.
    later: Vec<Segmentation>,
    /// Where the first constraint came from.
    source: &'static str,
    /// Sd of the scans' height noise the self-calibration assumes (mm).
    pub noise_mm: f64,
}

impl PlanningFrame {
    /// The frame of a run whose first scan is `first`.
    pub fn from_first_scan(cfg: &LoopConfig, scenario: &Scenario, first: &Scan) -> Result<Self> {
        let gseed = scenario.geometry_seed(cfg.opts.seed);
        let (mut target, outline) = scenario.objective_on(&first.surface, gseed);
        let (mut constraint, allowance_mm, source) = match first.constraint(&cfg.grid, &cfg.segment_params(0))? {
            Some((c, a)) => (c, a, "segmented first scan"),
            None => (
                declared_constraint(cfg, scenario, &first.surface)?,
                0.0,
                "declared structures on the first scan",
            ),
        };
        let mut roi = scenario.roi_on(&first.surface, &target, &constraint);
        // Cells no OCT field saw lie outside the ROI with nothing to remove (the fields
        // cover the ROI and a margin). What lies under them is unknown: where the scans
        // show structures to protect, the planner may not lower those cells at all. (A
        // scene without structures keeps its unconstrained planner: a no-go band at the
        // fields' edge alone would switch every tree to constrained, robust planning.)
        let constrained = constraint.iter().any(|c| c.is_finite());
        for (i, _) in first.unseen.iter().enumerate().filter(|(_, u)| **u) {
            target[i] = first.surface.z_mm[i];
            roi[i] = 0.0;
            if constrained {
                constraint[i] = first.surface.z_mm[i];
            }
        }
        let from_scan = !first.oct.is_empty();
        Ok(PlanningFrame {
            z0: first.surface.clone(),
            target,
            outline,
            roi,
            first: Segmentation {
                scan: 0,
                constraint,
                allowance_mm,
            },
            later: Vec::new(),
            source,
            noise_mm: cfg.rig.speckle_sd_mm.max(if from_scan { 0.01 } else { 0.0 }),
        })
    }

    /// The event that says which constraint the planner respects.
    pub fn event(&self) -> LoopEvent {
        LoopEvent::Constraint {
            protected_cells: self.first.constraint.iter().filter(|c| c.is_finite()).count(),
            source: self.source,
        }
    }

    /// Adds the segmentation of later scan number `k`, when it is an OCT scan and the
    /// scenario re-segments.
    pub fn add_scan(&mut self, cfg: &LoopConfig, k: usize, scan: &Scan) -> Result<()> {
        if !cfg.resegment {
            return Ok(());
        }
        if let Some((constraint, allowance_mm)) = scan.constraint(&cfg.grid, &cfg.segment_params(k as u64))? {
            self.later.push(Segmentation {
                scan: k,
                constraint,
                allowance_mm,
            });
        }
        Ok(())
    }

    /// The scene the planner plans on, in the estimated truth frame: the first scan's
    /// objective and constraint moved by the first scan's estimated position, merged with
    /// the later segmentations; against the plant's worst case where the loop plans so;
    /// raised by the current scan's own error (the true surface may lie that much below
    /// the belief).
    pub fn scene(&self, cfg: &LoopConfig, cal: &SelfCal, belief: &Belief) -> Scene {
        let grid = &cfg.grid;
        let d0 = cfg.scan_position(cal, self.first.scan);
        let z0 = frame::surface_to_truth(&self.z0, d0);
        let target = frame::values_to_truth(grid, &self.target, d0);
        let roi = frame::values_to_truth(grid, &self.roi, d0);
        let mut base = frame::constraint_to_truth(grid, &self.first.constraint, d0);
        let mut a = self.first.allowance_mm as f32;
        for s in &self.later {
            let ck = frame::constraint_to_truth(grid, &s.constraint, cfg.scan_position(cal, s.scan));
            for (b, c) in base.iter_mut().zip(&ck) {
                *b = if b.is_finite() && c.is_finite() {
                    b.min(*c)
                } else {
                    b.max(*c)
                };
            }
            a = a.max(s.allowance_mm as f32);
        }
        let mut c = if cfg.allowance_now(cal) {
            worst_case_constraint(
                grid,
                &base,
                &belief.surface.z_mm,
                &cfg.rig,
                &cfg.laser,
                cfg.self_calibrate && cal.calibrated(),
            )
        } else {
            base
        };
        // The segmentation's allowance for its own error and the scan's error below the
        // belief are independent: they add in quadrature.
        for (c, b) in c.iter_mut().zip(&belief.below) {
            if c.is_finite() {
                *c += (a * a + b * b).sqrt() - a;
            }
        }
        Scene::new(z0, target, c, roi, self.outline.clone())
    }
}

/// The scenario's structures placed on the first scan: a preoperative plan registered to
/// it, so off by that scan's own placement error (the repositioning error: the plan is
/// laid on the scan as if the probe sat where it was sent). Where the loop learns the rig
/// nothing else grows the constraint laterally (the worst-case allowance, which covers
/// the repositioning error, is off once it has calibrated, and the robust samples shift
/// the shots, not the constraint's footprint, so a cell beside the structure's declared
/// edge is never checked at all): it is grey-dilated by the bound `mean + 3 sd` of that
/// error plus one cell. Without this, `scenarios/unseen/spline_s_vessel.toml` seed 1 cut
/// 0.5–0.7 mm into the constraint at the S-vessel's flank, on cells the planning
/// constraint left unconstrained (70 uncovered cells at the end of the run).
fn declared_constraint(cfg: &LoopConfig, scenario: &Scenario, first: &Heightfield) -> Result<Vec<f32>> {
    let c = scenario.constraint_on(first)?;
    if !cfg.learns || !c.iter().any(|v| v.is_finite()) {
        return Ok(c);
    }
    let bound = cfg.rig.reposition_bound_mm();
    if bound <= 0.0 {
        return Ok(c);
    }
    Ok(crate::see::oct::segment::dilate(
        &cfg.grid,
        &c,
        bound + cfg.grid.spacing_mm,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::RunOptions;
    use crate::scenario::{test_scenario, Mode};

    fn cfg(sc: &Scenario, grid: crate::model::heightfield::Grid) -> LoopConfig {
        let opts = RunOptions {
            mode: Mode::Feedback,
            ideal: true,
            seed: 3,
            learn_rig: true,
        };
        LoopConfig::new(sc, grid, opts)
    }

    #[test]
    fn a_surface_scan_plans_on_the_declared_structures_placed_on_it_and_later_scans_add_nothing() {
        let sc = test_scenario(
            "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.0, 0.0]\nradius_mm = 1.0\ntop_below_surface_mm = 0.5\n",
        );
        let scene = sc.build_scene(3).unwrap();
        let cfg = cfg(&sc, *scene.grid());
        // A scan 0.1 mm above the truth: the objective and the structure follow it.
        let mut surface = scene.z0.clone();
        surface.z_mm.iter_mut().for_each(|z| *z += 0.1);
        let scan = Scan::surface(surface, 0.0);
        let mut f = PlanningFrame::from_first_scan(&cfg, &sc, &scan).unwrap();
        assert!(matches!(
            f.event(),
            LoopEvent::Constraint { protected_cells, source: "declared structures on the first scan" } if protected_cells > 0
        ));
        let cal = SelfCal::new(&cfg.rig);
        let belief = Belief::from_first_scan(&cfg, &cal, &scan);
        let s = f.scene(&cfg, &cal, &belief);
        let g = scene.grid();
        let centre = g.index(g.nx / 2, g.ny / 2);
        assert!((s.constraint[centre] - scene.constraint[centre] - 0.1).abs() < 1e-4);
        assert!((s.target[centre] - scene.target[centre] - 0.1).abs() < 1e-4);
        f.add_scan(&cfg, 1, &scan).unwrap();
        assert!(f.later.is_empty(), "a surface scan carries no volume to segment");
    }

    /// A loop that learns the rig grows the declared structures' constraint by the first
    /// scan's placement bound plus a cell (the registration of the declared plan to that
    /// scan is off by its repositioning error); one that does not learn plans against the
    /// worst-case allowance instead and keeps them as declared, as does an exact rig.
    #[test]
    fn a_learning_loop_grows_the_declared_constraint_by_the_first_scans_placement_error() {
        let sc = test_scenario(
            "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.0, 0.0]\nradius_mm = 1.0\ntop_below_surface_mm = 0.5\n",
        );
        let scene = sc.build_scene(3).unwrap();
        let g = *scene.grid();
        let scan = Scan::surface(scene.z0.clone(), 0.0);
        let declared = sc.constraint_on(&scene.z0).unwrap();
        let grown = |ideal: bool, learn_rig: bool| {
            let opts = RunOptions {
                mode: Mode::Feedback,
                ideal,
                seed: 3,
                learn_rig,
            };
            let cfg = LoopConfig::new(&sc, g, opts);
            let f = PlanningFrame::from_first_scan(&cfg, &sc, &scan).unwrap();
            let n = |c: &[f32]| c.iter().filter(|v| v.is_finite()).count();
            (n(&f.first.constraint), n(&declared))
        };
        let (learning, as_declared) = grown(false, true);
        // The 0.071 ± 0.009 mm repositioning bound plus a cell: a one-cell rim around
        // the sphere's ~314-cell footprint.
        assert!(
            learning > as_declared + 40 && learning < as_declared + 120,
            "{as_declared} cells declared, {learning} grown"
        );
        assert_eq!(
            grown(false, false).0,
            as_declared,
            "no learning: the allowance covers it"
        );
        assert_eq!(
            grown(true, true).0,
            as_declared,
            "an exact rig places its scans exactly"
        );
    }

    #[test]
    fn where_two_scans_see_a_structure_the_lower_bound_wins_and_the_scan_error_raises_it() {
        let sc = test_scenario("");
        let scene = sc.build_scene(3).unwrap();
        let g = *scene.grid();
        let cfg = cfg(&sc, g);
        let scan = Scan::surface(scene.z0.clone(), 0.0);
        let mut f = PlanningFrame::from_first_scan(&cfg, &sc, &scan).unwrap();
        let (i, j) = (g.index(5, 5), g.index(6, 5));
        f.first.constraint[i] = -1.0;
        f.first.allowance_mm = 0.03;
        let mut later = vec![f32::NEG_INFINITY; g.len()];
        later[i] = -1.2;
        later[j] = -0.8;
        f.later.push(Segmentation {
            scan: 1,
            constraint: later,
            allowance_mm: 0.04,
        });
        let cal = SelfCal::new(&cfg.rig);
        let mut belief = Belief::from_first_scan(&cfg, &cal, &scan);
        belief.below = vec![0.03; g.len()];
        let s = f.scene(&cfg, &cal, &belief);
        // The lower of the two bounds, and the one scan that saw the other cell; raised by
        // sqrt(a² + b²) − a with the larger allowance a = 0.04 and b = 0.03: 0.01 mm.
        assert!((s.constraint[i] + 1.2 - 0.01).abs() < 1e-6, "{}", s.constraint[i]);
        assert!((s.constraint[j] + 0.8 - 0.01).abs() < 1e-6, "{}", s.constraint[j]);
        assert_eq!(s.constraint[g.index(0, 0)], f32::NEG_INFINITY);
    }

    /// Cells no OCT field saw: nothing to remove and outside the ROI; with a structure
    /// somewhere in view, no-go as well.
    #[test]
    fn unseen_cells_hold_no_objective_and_are_no_go_where_structures_are_protected() {
        for (structures, no_go) in [
            ("", false),
            (
                "[[structures]]\nkind = \"sphere\"\ncenter_mm = [0.0, 0.0]\nradius_mm = 0.5\ntop_below_surface_mm = 1.0\n",
                true,
            ),
        ] {
            let sc = test_scenario(structures);
            let scene = sc.build_scene(3).unwrap();
            let g = *scene.grid();
            let cfg = cfg(&sc, g);
            let mut scan = Scan::surface(scene.z0.clone(), 0.0);
            // A column of cells inside the objective, unseen.
            let unseen: Vec<usize> = (0..g.ny).map(|iy| g.index(g.nx / 2 + 2, iy)).collect();
            for &i in &unseen {
                scan.unseen[i] = true;
            }
            let f = PlanningFrame::from_first_scan(&cfg, &sc, &scan).unwrap();
            let inside = g.index(g.nx / 2 + 2, g.ny / 2);
            assert!(scene.target[inside] < scene.z0.z_mm[inside] - 0.1, "the cell is in the objective");
            assert_eq!(f.target[inside], scan.surface.z_mm[inside]);
            assert!(unseen.iter().all(|&i| f.roi[i] == 0.0));
            let c = f.first.constraint[inside];
            if no_go {
                assert_eq!(c, scan.surface.z_mm[inside], "no-go with a structure in view");
            } else {
                assert_eq!(c, f32::NEG_INFINITY, "no constraint without structures");
            }
            // A seen cell keeps its objective.
            let seen = g.index(g.nx / 2 - 2, g.ny / 2);
            assert!(f.target[seen] < scan.surface.z_mm[seen] - 0.1);
            assert!(f.roi[seen] > 0.0);
        }
    }
}
