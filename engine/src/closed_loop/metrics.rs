//! Resection metrics over the ROI (SPEC §5).
//!
//! With initial surface `z0`, target `t`, surface `z`, error `e = z - t`, removed depth
//! `d = max(0, z0 - z)` and objective depth `g = z0 - t`:
//! RMSE = sqrt(mean e²); MAE = mean |e|; %OC = 100 Σ max(0, -e) / Σ g;
//! %UC = 100 Σ max(0, e) / Σ g; IoU = Σ min(d, g) / Σ max(d, g).
//!
//! Beyond the ROI (the whole grid, since a tilted or misplaced shot can cut outside it):
//! `collateral_mm3 = Σ max(0, t - z) · cell area`, the healthy tissue removed below the
//! objective (where nothing is to be removed `t = z0`, so every cut there counts), and
//! `max_overcut_mm = max(0, max(t - z))`, the deepest cut below the objective, and
//! `min_clearance_mm = min(z - c)` over the cells with a constraint (negative where the
//! surface crossed it; `None` where the scene has no constraint).

use crate::model::scene::Scene;
use serde::Serialize;

/// Metrics of one surface against a scene's objective.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Metrics {
    /// Root-mean-square error (mm).
    pub rmse_mm: f64,
    /// Mean absolute error (mm).
    pub mae_mm: f64,
    /// Overcut relative to the objective volume (%).
    pub overcut_pct: f64,
    /// Undercut relative to the objective volume (%).
    pub undercut_pct: f64,
    /// Intersection over union of removed and objective volume (0–1).
    pub iou: f64,
    /// Objective volume Σ g · cell area (mm³).
    pub objective_volume_mm3: f64,
    /// Removed volume Σ d · cell area (mm³).
    pub removed_volume_mm3: f64,
    /// Cells anywhere on the grid where the surface lies below the constraint.
    pub constraint_violations: usize,
    /// Healthy tissue removed below the objective anywhere on the grid (mm³).
    pub collateral_mm3: f64,
    /// Deepest cut below the objective anywhere on the grid (mm, ≥ 0).
    pub max_overcut_mm: f64,
    /// Smallest height of the surface above the constraint over the cells that have one
    /// (mm; negative for a violation); `None` where the scene has no constraint.
    pub min_clearance_mm: Option<f64>,
}

/// Computes the metrics of surface `z` (row-major, the scene's grid).
pub fn compute(scene: &Scene, z: &[f32]) -> Metrics {
    let (mut se, mut ae, mut o, mut u, mut g_sum, mut inter, mut union, mut removed, mut n) =
        (0.0f64, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0usize);
    for (((&zi, &ti), &z0), &w) in z.iter().zip(&scene.target).zip(&scene.z0.z_mm).zip(&scene.roi) {
        if w <= 0.0 {
            continue;
        }
        let (zi, ti, z0) = (zi as f64, ti as f64, z0 as f64);
        let e = zi - ti;
        let d = (z0 - zi).max(0.0);
        let g = (z0 - ti).max(0.0);
        se += e * e;
        ae += e.abs();
        o += (-e).max(0.0);
        u += e.max(0.0);
        g_sum += g;
        inter += d.min(g);
        union += d.max(g);
        removed += d;
        n += 1;
    }
    let nn = n.max(1) as f64;
    let area = scene.grid().cell_area_mm2();
    let (mut collateral, mut max_over) = (0.0f64, 0.0f64);
    for (&zi, &ti) in z.iter().zip(&scene.target) {
        let o = (ti as f64 - zi as f64).max(0.0);
        collateral += o;
        max_over = max_over.max(o);
    }
    let pct = |v: f64| if g_sum > 0.0 { 100.0 * v / g_sum } else { 0.0 };
    Metrics {
        rmse_mm: (se / nn).sqrt(),
        mae_mm: ae / nn,
        overcut_pct: pct(o),
        undercut_pct: pct(u),
        iou: if union > 0.0 { inter / union } else { 1.0 },
        objective_volume_mm3: g_sum * area,
        removed_volume_mm3: removed * area,
        constraint_violations: violations(scene, z),
        collateral_mm3: collateral * area,
        max_overcut_mm: max_over,
        min_clearance_mm: closest_approach(&scene.constraint, z).map(|(_, d)| d),
    }
}

/// How far the planning constraint `plan` lies above the true one `truth`: the smallest
/// `plan - truth` over the cells where both are finite (mm; negative where the planner
/// let the surface go lower than the truth allows; `None` where they share no cell), and
/// the cells with a true constraint the planner had none for (it did not see the
/// structure there).
pub fn constraint_gap(truth: &[f32], plan: &[f32]) -> (Option<f64>, usize) {
    let (mut gap, mut uncovered) = (None::<f64>, 0);
    for (&t, &p) in truth.iter().zip(plan) {
        if !t.is_finite() {
            continue;
        }
        if p.is_finite() {
            let d = p as f64 - t as f64;
            gap = Some(gap.map_or(d, |g| g.min(d)));
        } else {
            uncovered += 1;
        }
    }
    (gap, uncovered)
}

/// The cell where surface `z` comes closest to constraint `c` (or crosses it deepest) and
/// its clearance `z - c` (mm, computed in f64 from the f32 heights), over the cells with a
/// finite constraint; `None` where there is none. Ties go to the first cell in row-major
/// order.
pub fn closest_approach(c: &[f32], z: &[f32]) -> Option<(usize, f64)> {
    c.iter()
        .zip(z)
        .enumerate()
        .filter(|(_, (c, _))| c.is_finite())
        .map(|(i, (&c, &z))| (i, z as f64 - c as f64))
        .fold(None, |best: Option<(usize, f64)>, (i, d)| match best {
            Some((_, b)) if b <= d => best,
            _ => Some((i, d)),
        })
}

/// The IoU ceiling of a flat-topped tool: the most a tool of radius `r_tool_mm` can remove
/// without any overcut is the grey-scale opening by that disc of the allowed depth map
/// `z0 - t` (the objective, already raised to the constraint); with a lateral uncertainty
/// `u_mm` the allowed depth is first eroded by a disc of that radius (a cut placed up to
/// `u` off must still stay above the objective). The removed depth never exceeds the
/// objective's, so the IoU is their ratio of sums over the ROI.
pub fn iou_ceiling(scene: &Scene, r_tool_mm: f64, u_mm: f64) -> f64 {
    let grid = scene.grid();
    let allowed: Vec<f32> = scene
        .z0
        .z_mm
        .iter()
        .zip(&scene.target)
        .map(|(z0, t)| (z0 - t).max(0.0))
        .collect();
    let dilate = |v: &[f32], r: f64| crate::see::oct::segment::dilate(grid, v, r);
    let erode = |v: &[f32], r: f64| {
        let neg: Vec<f32> = v.iter().map(|x| -x).collect();
        dilate(&neg, r).iter().map(|x| -x).collect::<Vec<f32>>()
    };
    let a = if u_mm > 0.0 {
        erode(&allowed, u_mm)
    } else {
        allowed.clone()
    };
    let r = r_tool_mm.max(0.0);
    let opened = if r > 0.0 { dilate(&erode(&a, r), r) } else { a };
    let (mut removed, mut objective) = (0.0f64, 0.0f64);
    for ((o, g), w) in opened.iter().zip(&allowed).zip(&scene.roi) {
        if *w > 0.0 {
            removed += o.min(*g).max(0.0) as f64;
            objective += *g as f64;
        }
    }
    if objective > 0.0 {
        removed / objective
    } else {
        1.0
    }
}

/// Cells where `z < c`.
pub fn violations(scene: &Scene, z: &[f32]) -> usize {
    z.iter().zip(&scene.constraint).filter(|(z, c)| z < c).count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heightfield::{Grid, Heightfield};

    #[test]
    fn the_ceiling_of_a_square_well_is_its_area_less_the_rounded_corners() {
        // A 3 × 3 mm well: a 0.5 mm disc clears all but its four corners, r²(4 - π) each
        // corner pair; a lateral uncertainty of 0.2 mm shrinks it by a 0.2 mm rim.
        let g = Grid::centered(60, 60, 0.1, [0.0, 0.0]);
        let z0 = Heightfield::flat(g, 0.0);
        let t: Vec<f32> = (0..g.len())
            .map(|i| {
                let (x, y) = (g.x_mm(i % 60), g.y_mm(i / 60));
                if x.abs() < 1.5 && y.abs() < 1.5 {
                    -1.0
                } else {
                    0.0
                }
            })
            .collect();
        let c = vec![f32::NEG_INFINITY; g.len()];
        let roi = vec![1.0; g.len()];
        let sc = Scene::new(z0, t, c, roi, vec![]);
        let full = iou_ceiling(&sc, 0.0, 0.0);
        assert!((full - 1.0).abs() < 1e-9);
        let tool = iou_ceiling(&sc, 0.5, 0.0);
        // On the 0.1 mm grid the rounded corners come out a few cells larger.
        let want = 1.0 - 0.25 * (4.0 - std::f64::consts::PI) / 9.0;
        assert!(tool < 1.0 && (tool - want).abs() < 0.03, "{tool} vs {want}");
        let blurred = iou_ceiling(&sc, 0.5, 0.2);
        assert!(blurred < tool - 0.1 && blurred > 0.5, "{blurred}");
    }

    /// A 4-cell ROI, all at z0 = 0 with target -2 (objective volume 4 * 2 * 0.01 mm³ = 0.08).
    fn scene() -> Scene {
        let g = Grid::centered(3, 2, 0.1, [0.0, 0.0]);
        let z0 = Heightfield::flat(g, 0.0);
        let mut t = vec![-2.0f32; 6];
        t[2] = 0.0; // outside objective
        t[5] = 0.0;
        let roi = vec![1.0, 1.0, 0.0, 1.0, 1.0, 0.0];
        Scene::new(z0, t, vec![f32::NEG_INFINITY; 6], roi, vec![])
    }

    #[test]
    fn perfect_cut_scores_perfectly() {
        let s = scene();
        let m = compute(&s, &s.target.clone());
        assert_eq!(
            (m.rmse_mm, m.mae_mm, m.overcut_pct, m.undercut_pct, m.iou),
            (0.0, 0.0, 0.0, 0.0, 1.0)
        );
        assert!((m.objective_volume_mm3 - 0.08).abs() < 1e-12);
        assert!((m.removed_volume_mm3 - 0.08).abs() < 1e-12);
    }

    #[test]
    fn hand_made_surface_gives_hand_worked_metrics() {
        // Cells (ROI only): z = -2 (exact), -1 (1 under), -3 (1 over), 0 (2 under).
        let s = scene();
        let z = vec![-2.0, -1.0, 5.0, -3.0, 0.0, 5.0];
        let m = compute(&s, &z);
        // e = 0, 1, -1, 2 → RMSE = sqrt(6/4), MAE = 1.
        assert!((m.rmse_mm - 1.5f64.sqrt()).abs() < 1e-12);
        assert!((m.mae_mm - 1.0).abs() < 1e-12);
        // Σg = 8; overcut 1 → 12.5 %; undercut 3 → 37.5 %.
        assert!((m.overcut_pct - 12.5).abs() < 1e-12);
        assert!((m.undercut_pct - 37.5).abs() < 1e-12);
        // d = 2, 1, 3, 0; min(d,g) = 2+1+2+0 = 5; max = 2+2+3+2 = 9.
        assert!((m.iou - 5.0 / 9.0).abs() < 1e-12);
        assert!((m.removed_volume_mm3 - 0.06).abs() < 1e-12);
    }

    #[test]
    fn untouched_surface_has_zero_iou_and_full_undercut() {
        let s = scene();
        let m = compute(&s, &s.z0.z_mm.clone());
        assert_eq!(m.iou, 0.0);
        assert!((m.undercut_pct - 100.0).abs() < 1e-12);
        assert_eq!(m.overcut_pct, 0.0);
    }

    #[test]
    fn collateral_counts_cuts_below_the_objective_outside_the_roi_too() {
        // Cell 2 lies outside the ROI and outside the objective (t = z0 = 0): a cut of
        // 0.5 mm there is collateral but no %OC; cell 3 is overcut by 1 mm inside the ROI.
        let s = scene();
        let mut z = s.target.clone();
        z[2] = -0.5;
        let m = compute(&s, &z);
        assert_eq!(m.overcut_pct, 0.0);
        assert!((m.collateral_mm3 - 0.5 * 0.01).abs() < 1e-9 && (m.max_overcut_mm - 0.5).abs() < 1e-9);
        z[3] = -3.0;
        let m = compute(&s, &z);
        assert!((m.collateral_mm3 - 1.5 * 0.01).abs() < 1e-9 && (m.max_overcut_mm - 1.0).abs() < 1e-9);
        let exact = compute(&s, &s.target.clone());
        assert_eq!((exact.collateral_mm3, exact.max_overcut_mm), (0.0, 0.0));
    }

    #[test]
    fn collateral_is_zero_for_interior_shots_and_positive_when_tilted_shots_pass_the_roi() {
        use crate::model::shot::Shot;
        use crate::plant::{Plant, PlantParams};
        // A 4 × 4 × 2 mm well, ROI = the well itself (no margin).
        let g = Grid::centered(80, 80, 0.1, [0.0, 0.0]);
        let z0 = Heightfield::flat(g, 0.0);
        let t = crate::model::scene::rect_well(&z0, [0.0, 0.0], [4.0, 4.0], 2.0);
        let roi = crate::model::scene::roi_from_objective(&z0, &t, 0.0);
        let sc = Scene::new(z0.clone(), t, vec![f32::NEG_INFINITY; g.len()], roi, vec![]);
        let laser = crate::model::lti::Laser {
            lti: crate::LtiParams::default(),
            exposure_s: 1.5,
            incidence: false,
        };
        let fire = |p: PlantParams, shots: &[Shot]| {
            let mut plant = Plant::new(z0.clone(), p, laser, 1);
            for s in shots {
                plant.fire(s).unwrap();
            }
            compute(&sc, &plant.surface.z_mm)
        };
        let shot = |x: f64, y: f64, tilt_y: f64| Shot {
            x_mm: x,
            y_mm: y,
            z_mm: 0.0,
            tilt_x_rad: 0.0,
            tilt_y_rad: tilt_y,
            duty_pct: 40.0,
        };
        // Three 1.06 mm deep craters of radius 0.69 mm, 2 mm or more apart, well inside.
        let interior = fire(
            PlantParams::ideal(),
            &[shot(-1.0, -1.0, 0.0), shot(1.0, -1.0, 0.0), shot(0.0, 1.0, 0.0)],
        );
        assert!(interior.removed_volume_mm3 > 0.5);
        assert_eq!((interior.collateral_mm3, interior.max_overcut_mm), (0.0, 0.0));
        // Shots aimed just inside the edge at x = 2 mm, apart in y, tilted 10° outward
        // (v_x > 0 for a negative tilt about y), with the default plant: each crater, ~1.1
        // mm deep (less than the well), reaches past the ROI.
        let edge = fire(
            PlantParams::default(),
            &[shot(1.6, -1.2, -0.17), shot(1.6, 0.0, -0.17), shot(1.6, 1.2, -0.17)],
        );
        assert!(edge.collateral_mm3 > 0.01 && edge.max_overcut_mm > 0.1, "{edge:?}");
        assert_eq!(edge.overcut_pct, 0.0, "the ROI-only %OC misses it: {edge:?}");
    }

    #[test]
    fn violations_count_cells_below_the_constraint() {
        let mut s = scene();
        s.constraint[1] = -0.5;
        s.constraint[2] = 1.0;
        let z = vec![0.0, -1.0, 0.5, 0.0, 0.0, 0.0];
        assert_eq!(compute(&s, &z).constraint_violations, 2);
        assert_eq!(compute(&s, &z).min_clearance_mm, Some(-0.5));
        assert_eq!(
            closest_approach(&s.constraint, &z),
            Some((1, -0.5)),
            "ties: the first cell"
        );
        s.constraint[2] = 0.25;
        assert_eq!(closest_approach(&s.constraint, &z), Some((1, -0.5)));
        s.constraint[1] = -1.5;
        assert_eq!(
            closest_approach(&s.constraint, &z),
            Some((2, 0.25)),
            "the smallest clearance, not a violation"
        );
        assert_eq!(
            compute(&scene(), &z).min_clearance_mm,
            None,
            "no constraint, no clearance"
        );
    }

    #[test]
    fn the_constraint_gap_is_the_lowest_planning_height_above_the_truth() {
        let ninf = f32::NEG_INFINITY;
        let truth = [ninf, -1.0, -1.0, -0.5, -2.0];
        let plan = [0.0, -0.75, -1.25, ninf, -1.0];
        assert_eq!(constraint_gap(&truth, &plan), (Some(-0.25), 1));
        assert_eq!(constraint_gap(&[ninf; 2], &[0.0, ninf]), (None, 0), "no truth, no gap");
    }
}
