use super::*;
use crate::model::heightfield::Grid;
use crate::model::kernels::{self, GridInfo, KernelShot, Model};
use crate::model::lti::LtiParams;

fn laser() -> Laser {
    Laser {
        lti: LtiParams::default(),
        exposure_s: 1.5,
        incidence: false,
    }
}

fn shot(x: f64) -> Shot {
    Shot {
        x_mm: x,
        y_mm: 0.0,
        z_mm: 0.0,
        tilt_x_rad: 0.0,
        tilt_y_rad: 0.0,
        duty_pct: 50.0, // 6.75 J
    }
}

/// Removed volume (mm³) of `after` below `before`.
fn removed(before: &Heightfield, after: &Heightfield) -> f64 {
    let a = before.grid.cell_area_mm2();
    before
        .z_mm
        .iter()
        .zip(&after.z_mm)
        .map(|(b, z)| (b - z).max(0.0) as f64 * a)
        .sum()
}

#[test]
fn debris_dims_each_shot_until_the_window_is_cleaned() {
    let g = Grid::centered(60, 20, 0.1, [0.0, 0.0]);
    let p = PlantParams {
        debris_loss_per_shot: 0.03,
        clean_every: 3,
        ..PlantParams::ideal()
    };
    let mut plant = Plant::new(Heightfield::flat(g, 0.0), p, laser(), 1);
    let t: Vec<f64> = (0..7)
        .map(|k| plant.fire(&shot(-2.5 + 0.8 * k as f64)).unwrap().transmission)
        .collect();
    let want = [1.0, 0.97, 0.9409, 1.0, 0.97, 0.9409, 1.0];
    for (a, b) in t.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{t:?}");
    }
}

#[test]
fn ideal_plant_cuts_what_the_planners_kernel_predicts() {
    // Tilted shots on an uneven surface: the plant's own cut with every effect off agrees
    // with kernels::apply_shot (f32, polynomial profile) to within 1e-4 mm.
    let g = Grid::centered(50, 50, 0.1, [0.0, 0.0]);
    let z0 = Heightfield::from_fn(g, |x, y| (0.1 * (1.3 * x).sin() * (0.7 * y).cos()) as f32);
    let mut plant = Plant::new(z0.clone(), PlantParams::ideal(), laser(), 1);
    let mut model = z0.clone();
    let lti = LtiParams::default();
    for (k, (x, tx, ty, duty)) in [
        (0.0, 0.0, 0.0, 50.0),
        (0.4, 0.1, -0.05, 70.0),
        (-0.5, -0.12, 0.08, 35.0),
    ]
    .into_iter()
    .enumerate()
    {
        let s = Shot {
            x_mm: x,
            y_mm: 0.2 * k as f64,
            z_mm: model.sample(x, 0.2 * k as f64) as f64,
            tilt_x_rad: tx,
            tilt_y_rad: ty,
            duty_pct: duty,
        };
        let f = plant.fire(&s).unwrap();
        assert_eq!((f.x_mm, f.heat_gain), (x as f32, 1.0));
        let ks = KernelShot::of(&s, &laser()).unwrap();
        let (lo, hi) = model.min_max();
        kernels::apply_shot(
            &GridInfo::from(&g),
            &Model::from(&lti),
            &mut model.z_mm,
            &[],
            &ks,
            lo,
            hi,
        );
    }
    let worst = plant
        .surface
        .z_mm
        .iter()
        .zip(&model.z_mm)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "{worst}");
    assert!(removed(&z0, &plant.surface) > 1.0);
    assert_eq!(plant.scan(), plant.surface, "an ideal scan is exact");
}

#[test]
fn the_default_plant_is_not_the_planner() {
    // Same shot, default plant without noise: the crater differs from the model's — by
    // more than 0.1 mm somewhere at 30 % and at 90 % duty (a bowed floor, a sloped wall, a
    // different radius law), and at 20 % duty (below the model's threshold) it cuts.
    let g = Grid::centered(40, 40, 0.05, [0.0, 0.0]);
    let quiet = PlantParams {
        energy_noise: false,
        shape_spread: false,
        crater_ellipticity_sd: 0.0,
        pointing_mm: [0.0, 0.0],
        pointing_jitter_mm: 0.0,
        rayleigh_range_mm: 0.0,
        debris_loss_per_shot: 0.0,
        heat_gain: 0.0,
        drift_sd_pct_per_min: 0.0,
        ..PlantParams::default()
    };
    let crater = |p: &PlantParams, duty: f64| {
        let mut plant = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 3);
        plant
            .fire(&Shot {
                duty_pct: duty,
                ..shot(0.0)
            })
            .unwrap();
        plant.surface
    };
    let ideal = PlantParams::ideal();
    for duty in [30.0, 90.0] {
        let (a, b) = (crater(&quiet, duty), crater(&ideal, duty));
        let worst = a
            .z_mm
            .iter()
            .zip(&b.z_mm)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst > 0.1,
            "{duty} %: the plant's crater is within {worst} mm of the model's"
        );
    }
    let flat = Heightfield::flat(g, 0.0);
    assert!(removed(&flat, &crater(&quiet, 20.0)) > 1e-3);
    assert_eq!(removed(&flat, &crater(&ideal, 20.0)), 0.0);
}

#[test]
fn a_tilted_beam_shifts_the_crater_along_its_direction() {
    // A 10° tilt about y (v_x = -sin 10°) at 90 %: every ablated point moves by d sin(10°)
    // toward -x. Seen from above, the deep floor's +x edge comes in by the floor's shift
    // D sin(10°) (the trailing wall becomes a ramp); the floor moved under the -x rim is
    // hidden beneath the overhang, so the heightfield's -x edge stays near the rim.
    let g = Grid::centered(80, 60, 0.025, [0.0, 0.0]);
    // The geometry, not the calibration: a flat-floored tapered crater.
    let base = PlantParams {
        crater: CraterFamily::Tapered,
        crater_radius_law: CraterRadiusLaw::Quadratic,
        crater_radius_mm: 0.80,
        crater_wall: 0.08,
        crater_floor: 0.08,
        crater_a_mm_per_j: 0.338,
        threshold_j: 1.939,
        crater_shielding_j: 0.0,
        ..PlantParams::ideal()
    };
    let tilt = 10f64.to_radians();
    let floor_edges = |p: PlantParams| {
        let mut plant = Plant::new(Heightfield::flat(g, 0.0), p, laser(), 1);
        plant
            .fire(&Shot {
                tilt_y_rad: tilt,
                duty_pct: 90.0,
                ..shot(0.0)
            })
            .unwrap();
        let d = 0.338 * (10.03 - 1.939);
        let deep: Vec<f64> = (0..g.len())
            .filter(|&i| -plant.surface.z_mm[i] as f64 > 0.85 * d * tilt.cos())
            .map(|i| g.x_mm(i % g.nx))
            .collect();
        let lo = deep.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = deep.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lo, hi, d)
    };
    let (lo_off, hi_off, d) = floor_edges(base.clone());
    let (lo_on, hi_on, _) = floor_edges(PlantParams {
        tilt_shift: true,
        ..base
    });
    let want = d * tilt.sin();
    let moved = hi_off - hi_on;
    assert!(
        (moved - want).abs() < 0.15 * want + 2.0 * g.spacing_mm,
        "{moved} vs {want}"
    );
    assert!(lo_on <= lo_off && lo_off - lo_on < 0.15, "{lo_on} vs {lo_off}");
}

#[test]
fn fluence_falls_with_incidence_on_a_sloped_surface() {
    // A vertical beam on a 30° slope. Recession along the normal: the height falls by
    // A (E − φ / cos θ); the earlier law: A (E cos θ − φ). Both against no incidence.
    let g = Grid::centered(60, 60, 0.05, [0.0, 0.0]);
    let slope = 30f64.to_radians().tan();
    let z0 = Heightfield::from_fn(g, |x, _| (slope * x) as f32);
    let depth_at_axis = |incidence: bool, law: IncidenceLaw| {
        let p = PlantParams {
            incidence,
            incidence_law: law,
            ..PlantParams::ideal()
        };
        let mut plant = Plant::new(z0.clone(), p, laser(), 1);
        plant
            .fire(&Shot {
                duty_pct: 70.0,
                ..shot(0.0)
            })
            .unwrap();
        (z0.sample(0.0, 0.0) - plant.surface.sample(0.0, 0.0)) as f64
    };
    let off = depth_at_axis(false, IncidenceLaw::NormalRecession);
    let (e, phi, c) = (8.29, 1.939, 30f64.to_radians().cos());
    let normal = depth_at_axis(true, IncidenceLaw::NormalRecession) / off;
    let want = (e - phi / c) / (e - phi);
    assert!((normal - want).abs() < 0.01, "{normal} vs {want}");
    let cos = depth_at_axis(true, IncidenceLaw::CosFluence) / off;
    let want = (e * c - phi) / (e - phi);
    assert!((cos - want).abs() < 0.03, "{cos} vs {want}");
}

/// The slope is the surface's own under the beam: a floor cell two cells from a wall is cut
/// as a flat floor (the earlier ±0.45 mm stencil read it as part of the wall).
#[test]
fn a_floor_beside_a_wall_is_cut_as_a_floor() {
    let g = Grid::centered(80, 40, 0.05, [0.0, 0.0]);
    // A floor at z = -1 for x < 0.2 mm, a 60° wall up to z = 0 beyond it.
    let wall = 60f64.to_radians().tan();
    let z0 = Heightfield::from_fn(g, |x, _| (-1.0 + (wall * (x - 0.2)).clamp(0.0, 1.0)) as f32);
    let cut_at = |law: IncidenceLaw, x: f64| {
        let p = PlantParams {
            incidence_law: law,
            ..PlantParams::ideal()
        };
        let p = PlantParams { incidence: true, ..p };
        let mut plant = Plant::new(z0.clone(), p, laser(), 1);
        plant
            .fire(&Shot {
                duty_pct: 90.0,
                z_mm: -1.0,
                ..shot(0.0)
            })
            .unwrap();
        (z0.sample(x, 0.0) - plant.surface.sample(x, 0.0)) as f64
    };
    let flat = {
        let p = PlantParams::ideal();
        let mut plant = Plant::new(z0.clone(), p, laser(), 1);
        plant
            .fire(&Shot {
                duty_pct: 90.0,
                z_mm: -1.0,
                ..shot(0.0)
            })
            .unwrap();
        (z0.sample(0.1, 0.0) - plant.surface.sample(0.1, 0.0)) as f64
    };
    // x = 0.1 mm: two cells from the wall's foot.
    let normal = cut_at(IncidenceLaw::NormalRecession, 0.1);
    assert!((normal - flat).abs() < 1e-3 * flat.max(1.0), "{normal} vs {flat}");
    let cos = cut_at(IncidenceLaw::CosFluence, 0.1);
    assert!(
        cos < 0.95 * flat,
        "the wide stencil reads the floor as a slope: {cos} vs {flat}"
    );
}

#[test]
fn heat_builds_up_when_shots_repeat_nearby_and_decays_with_time() {
    let g = Grid::centered(40, 40, 0.05, [0.0, 0.0]);
    let p = PlantParams {
        heat_gain: 0.5,
        ..PlantParams::ideal()
    };
    let second = |wait_s: f64, dx: f64| {
        let mut plant = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 1);
        assert_eq!(plant.fire(&shot(0.0)).unwrap().heat_gain, 1.0, "a cold start");
        plant.wait(wait_s);
        plant.fire(&shot(dx)).unwrap().heat_gain
    };
    let soon = second(0.0, 0.0);
    // One shot period (3 s) later, at the same spot: (E/E_max)(s0²/s²)^1.5 with s0 = 0.4 mm,
    // s² = s0² + 2 · 0.14 · 3.
    let s0: f64 = 0.16;
    let h = 6.75 / LtiParams::default().e_max_j * (s0 / (s0 + 2.0 * 0.14 * 3.0)).powf(1.5);
    assert!((soon - (1.0 + 0.5 * h)).abs() < 1e-12, "{soon}");
    assert!(soon > 1.01);
    assert!(second(20.0, 0.0) < 1.0 + 0.3 * (soon - 1.0), "decays with time");
    assert!(second(0.0, 2.5) < 1.0 + 0.3 * (soon - 1.0), "decays with distance");
    let off = PlantParams {
        heat_gain: 0.0,
        ..p.clone()
    };
    let mut plant = Plant::new(Heightfield::flat(g, 0.0), off, laser(), 1);
    plant.fire(&shot(0.0)).unwrap();
    assert_eq!(plant.fire(&shot(0.0)).unwrap().heat_gain, 1.0);
}

#[test]
fn energy_drift_goes_both_ways_and_stays_bounded() {
    let g = Grid::centered(20, 20, 0.1, [0.0, 0.0]);
    let p = PlantParams {
        drift_sd_pct_per_min: 0.5,
        drift_max_pct: 5.0,
        ..PlantParams::ideal()
    };
    let factors: Vec<f64> = (0..40)
        .map(|seed| {
            let mut plant = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), seed);
            plant.wait(600.0);
            plant.drift_factor()
        })
        .collect();
    assert!(
        factors.iter().any(|f| *f > 1.01) && factors.iter().any(|f| *f < 0.99),
        "{factors:?}"
    );
    assert!(factors.iter().all(|f| (0.95 - 1e-12..=1.05 + 1e-12).contains(f)));
    let mut plant = Plant::new(Heightfield::flat(g, 0.0), p, laser(), 4);
    plant.wait(60.0);
    let f = plant.drift_factor();
    let d = plant.fire(&shot(0.0)).unwrap();
    assert!(
        (d.delivered_j - 6.75 * f).abs() < 1e-9,
        "{} vs {}",
        d.delivered_j,
        6.75 * f
    );
}

#[test]
fn bias_none_is_a_zero_mean_control_and_the_rig_bias_is_not() {
    let g = Grid::centered(80, 20, 0.1, [0.0, 0.0]);
    let mean_ratio = |p: PlantParams| {
        let mut plant = Plant::new(Heightfield::flat(g, 0.0), p, laser(), 9);
        for k in 0..300 {
            plant.fire(&shot(-3.5 + (k % 8) as f64)).unwrap();
        }
        plant.energy_scale()
    };
    let none = PlantParams {
        bias: Bias::None,
        ..PlantParams::default()
    };
    let e = none.effective();
    assert_eq!(
        (
            e.crater,
            e.pointing_mm,
            e.debris_loss_per_shot,
            e.heat_gain,
            e.tilt_shift,
            e.incidence
        ),
        (CraterFamily::Model, [0.0, 0.0], 0.0, 0.0, false, false)
    );
    assert!(
        e.energy_noise && e.shape_spread && e.speckle_sd_mm > 0.0,
        "the noise stays"
    );
    let r = mean_ratio(none);
    assert!((r - 1.0).abs() < 0.003, "{r}");
    assert!(mean_ratio(PlantParams::default()) < 0.97, "debris dims the default rig");
    // The model family's spread is symmetric: the mean drawn P is the nominal one.
    let model = PlantParams {
        crater: CraterFamily::Model,
        ..PlantParams::default()
    };
    let plant = Plant::new(Heightfield::flat(g, 0.0), model, laser(), 1);
    let m = (0..4000).map(|k| plant.shape(k).lti.p).sum::<f64>() / 4000.0;
    assert!((m - LtiParams::default().p).abs() < 0.3, "{m}");
}

#[test]
fn feedforward_and_feedback_see_the_same_draws_at_each_shot() {
    // Common random numbers: the draws of shot k do not depend on the scans between shots.
    let g = Grid::centered(60, 60, 0.1, [0.0, 0.0]);
    let p = PlantParams {
        drift_sd_pct_per_min: 0.0, // drift and heat depend on the clock, which scans move
        heat_gain: 0.0,
        ..PlantParams::default()
    };
    let mut ff = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 5);
    let mut fb = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 5);
    assert_eq!(ff.pointing_offset_mm(), fb.pointing_offset_mm());
    let mut a = Vec::new();
    let mut b = Vec::new();
    for k in 0..12 {
        let s = shot(-2.0 + 0.35 * k as f64);
        a.push(ff.fire(&s).unwrap());
        if k % 3 == 2 {
            fb.scan();
        }
        b.push(fb.fire(&s).unwrap());
    }
    assert_eq!(a, b);
    // Scan j has the same noise whenever it is taken.
    let (mut x, mut y) = (
        Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 5),
        Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 5),
    );
    x.fire(&shot(0.0)).unwrap();
    let sx = x.scan();
    let sy = y.scan();
    let flat_far = g.index(2, 2);
    assert_eq!(sx.z_mm[flat_far], sy.z_mm[flat_far], "same speckle on untouched tissue");
    let other = Plant::new(Heightfield::flat(g, 0.0), p, laser(), 6).scan();
    assert_ne!(other.z_mm[flat_far], sy.z_mm[flat_far]);
}

#[test]
fn defocus_and_energy_noise_weaken_deep_shots_on_average() {
    let g = Grid::centered(40, 40, 0.1, [0.0, 0.0]);
    let p = PlantParams {
        rayleigh_range_mm: 2.0,
        energy_noise: true,
        ..PlantParams::ideal()
    };
    let mut deep = Plant::new(Heightfield::flat(g, -2.0), p, laser(), 2);
    let f = deep
        .fire(&Shot {
            z_mm: -2.0,
            ..shot(0.0)
        })
        .unwrap();
    // dz = 2 mm = z_R: fluence halves.
    assert!((f.delivered_j / 6.75 - 0.5).abs() < 0.02, "{}", f.delivered_j);
}

#[test]
fn scan_adds_speckle_of_the_set_size_and_shifts_the_surface() {
    let g = Grid::centered(80, 80, 0.1, [0.0, 0.0]);
    let z0 = Heightfield::from_fn(g, |x, _| (0.1 * x) as f32);
    let p = PlantParams {
        speckle_sd_mm: 0.02,
        reposition_mm: [0.2, 0.0],
        ..PlantParams::ideal()
    };
    let mut plant = Plant::new(z0.clone(), p, laser(), 3);
    let s = plant.scan();
    let d: Vec<f64> = s.z_mm.iter().zip(&z0.z_mm).map(|(a, b)| (a - b) as f64).collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let sd = (d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
    // A 0.2 mm lateral shift on a 0.1 slope moves heights by at most 0.02 mm.
    assert!(mean.abs() <= 0.021 && mean.abs() > 1e-4, "mean {mean}");
    assert!((sd - 0.02).abs() < 0.002, "sd {sd}");
    assert_ne!(plant.scan(), s, "every scan has its own noise");
}

/// Near-threshold shots (where the cut is most sensitive to the incidence) on an uneven
/// surface: the incidence loss leaves no one-cell pit much deeper than the plant's own
/// crater family does without it (the normal is taken over the spot, not over one cell).
#[test]
fn incidence_does_not_drill_one_cell_pits() {
    use rand::Rng as _;
    let g = Grid::centered(60, 60, 0.1, [0.0, 0.0]);
    let z0 = crate::model::scene::uneven_surface(g, 0.05, 1.0, &mut crate::rng::rng_for(3, "s", 0));
    // The deepest drop of a cell below all eight of its neighbours (mm).
    let deepest_pit = |f: &Heightfield| {
        let mut worst = 0.0f32;
        for iy in 1..g.ny - 1 {
            for ix in 1..g.nx - 1 {
                let mut lowest = f32::INFINITY;
                for jy in iy - 1..=iy + 1 {
                    for jx in ix - 1..=ix + 1 {
                        if (jx, jy) != (ix, iy) {
                            lowest = lowest.min(f.z_mm[g.index(jx, jy)]);
                        }
                    }
                }
                worst = worst.max(lowest - f.z_mm[g.index(ix, iy)]);
            }
        }
        worst
    };
    let run = |incidence: bool| {
        let p = PlantParams {
            incidence,
            ..PlantParams::default()
        };
        let mut plant = Plant::new(z0.clone(), p, laser(), 5);
        let mut rng = crate::rng::rng_for(9, "shots", 0);
        for _ in 0..60 {
            plant
                .fire(&Shot {
                    x_mm: rng.random_range(-1.5..1.5),
                    y_mm: rng.random_range(-1.5..1.5),
                    z_mm: 0.0,
                    tilt_x_rad: rng.random_range(-0.1..0.1),
                    tilt_y_rad: rng.random_range(-0.1..0.1),
                    duty_pct: rng.random_range(21.0..32.0),
                })
                .unwrap();
        }
        deepest_pit(&plant.surface)
    };
    let (on, off) = (run(true), run(false));
    assert!(
        on < off + 0.1,
        "incidence drills pits {on} mm deep (without it {off} mm)"
    );
}

/// Fits of the nominal crater (no spread) with P held at 12.727, as Table II's A and sigma
/// were fitted: `(duty, A, sigma)` at 30, 50, 70, 90 % duty.
fn fitted_p_fixed(base: PlantParams) -> Vec<(f64, f64, f64)> {
    let g = Grid::centered(40, 40, 0.05, [0.0, 0.0]);
    let p = PlantParams {
        energy_noise: false,
        shape_spread: false,
        crater_ellipticity_sd: 0.0,
        pointing_mm: [0.0, 0.0],
        pointing_jitter_mm: 0.0,
        rayleigh_range_mm: 0.0,
        debris_loss_per_shot: 0.0,
        heat_gain: 0.0,
        drift_sd_pct_per_min: 0.0,
        ..base
    };
    [30.0, 50.0, 70.0, 90.0]
        .into_iter()
        .map(|duty| {
            let mut plant = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 1);
            plant
                .fire(&Shot {
                    duty_pct: duty,
                    ..shot(0.0)
                })
                .unwrap();
            let pts: Vec<[f64; 3]> = (0..g.len())
                .map(|i| [g.x_mm(i % g.nx), g.y_mm(i / g.nx), plant.surface.z_mm[i] as f64])
                .collect();
            let e = laser().energy_from_duty(duty).unwrap();
            let f =
                crate::see::fit::fit_crater(&pts, e, 1.939, crate::see::fit::PMode::Fixed(12.72661), "plant").unwrap();
            (duty, f.a_mm_per_j, f.sigma_mm)
        })
        .collect()
}

/// Table II's per-duty means (three trials each) of A (mm/J) and sigma (mm), and the sds
/// of its A and sigma columns.
const TABLE_II: [(f64, f64, f64); 4] = [
    (30.0, 0.371, 0.400),
    (50.0, 0.360, 0.511),
    (70.0, 0.272, 0.509),
    (90.0, 0.332, 0.512),
];
const TABLE_II_SD: (f64, f64) = (0.048, 0.054);

#[test]
fn fits_with_p_fixed_give_table_ii_per_duty_and_20_percent_duty_cuts() {
    // The nominal crater, fitted as the paper fitted (P held at 12.727, phi = 1.939 J).
    for ((duty, a, s), (_, wa, ws)) in fitted_p_fixed(PlantParams::default()).into_iter().zip(TABLE_II) {
        assert!((a - wa).abs() < TABLE_II_SD.0, "{duty} %: A {a:.3} vs Table II {wa}");
        assert!(
            (s - ws).abs() < TABLE_II_SD.1,
            "{duty} %: sigma {s:.3} vs Table II {ws}"
        );
    }
    // With the per-shot spread, over 4 sessions × Table II's 3 trials: the per-duty means
    // stay within the sds, and the spread of the fits is Table II's to within a factor 2.
    let g = Grid::centered(40, 40, 0.05, [0.0, 0.0]);
    let mut all = (Vec::new(), Vec::new());
    for (duty, wa, ws) in TABLE_II {
        let (mut a_sum, mut s_sum) = (0.0, 0.0);
        for session in 0..4u64 {
            for trial in 0..3u64 {
                let p = PlantParams {
                    energy_noise: false,
                    pointing_mm: [0.0, 0.0],
                    pointing_jitter_mm: 0.0,
                    rayleigh_range_mm: 0.0,
                    debris_loss_per_shot: 0.0,
                    heat_gain: 0.0,
                    drift_sd_pct_per_min: 0.0,
                    ..PlantParams::default()
                };
                let mut plant = Plant::new(Heightfield::flat(g, 0.0), p, laser(), 100 + session);
                plant.shots = (duty as u64 / 20) * 3 + trial;
                plant
                    .fire(&Shot {
                        duty_pct: duty,
                        ..shot(0.0)
                    })
                    .unwrap();
                let pts: Vec<[f64; 3]> = (0..g.len())
                    .map(|i| [g.x_mm(i % g.nx), g.y_mm(i / g.nx), plant.surface.z_mm[i] as f64])
                    .collect();
                let e = laser().energy_from_duty(duty).unwrap();
                let f = crate::see::fit::fit_crater(&pts, e, 1.939, crate::see::fit::PMode::Fixed(12.72661), "plant")
                    .unwrap();
                a_sum += f.a_mm_per_j / 12.0;
                s_sum += f.sigma_mm / 12.0;
                all.0.push(f.a_mm_per_j);
                all.1.push(f.sigma_mm);
            }
        }
        assert!(
            (a_sum - wa).abs() < TABLE_II_SD.0,
            "{duty} %: mean A {a_sum:.3} vs {wa}"
        );
        assert!(
            (s_sum - ws).abs() < TABLE_II_SD.1,
            "{duty} %: mean sigma {s_sum:.3} vs {ws}"
        );
    }
    let sd = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    };
    let (a_sd, s_sd) = (sd(&all.0), sd(&all.1));
    assert!(
        (0.5 * TABLE_II_SD.0..2.0 * TABLE_II_SD.0).contains(&a_sd),
        "sd of A {a_sd:.3}"
    );
    assert!(
        (0.5 * TABLE_II_SD.1..2.0 * TABLE_II_SD.1).contains(&s_sd),
        "sd of sigma {s_sd:.3}"
    );
    // 20 % duty (1.91 J, below the paper's phi = 1.939 J) cut in the paper: it cuts here.
    // With Table I's energy noise, at least 15 of 20 such shots cut.
    let cuts = (0..20u64)
        .filter(|&seed| {
            let mut plant = Plant::new(Heightfield::flat(g, 0.0), PlantParams::default(), laser(), seed);
            plant
                .fire(&Shot {
                    duty_pct: 20.0,
                    ..shot(0.0)
                })
                .unwrap();
            plant.surface.z_mm.iter().any(|z| *z < -1e-3)
        })
        .count();
    assert!(cuts >= 15, "{cuts} of 20 shots at 20 % duty cut");
    // The earlier radius law narrows to nothing near threshold; the fluence law does not.
    let quad = PlantParams {
        crater_radius_law: CraterRadiusLaw::Quadratic,
        crater_radius_mm: 0.80,
        threshold_j: 1.939,
        ..PlantParams::default()
    };
    let reach = |p: &PlantParams, e: f64| {
        let plant = Plant::new(Heightfield::flat(g, 0.0), p.clone(), laser(), 1);
        plant.shape(0).reach_mm(e) / (1.0 + plant.ellipse.0)
    };
    assert!(
        reach(&PlantParams::default(), 2.2) > 0.45,
        "{}",
        reach(&PlantParams::default(), 2.2)
    );
    assert!(reach(&quad, 2.2) < 0.5 * reach(&PlantParams::default(), 2.2));
}
