//! The ROI on simulated camera frames of scenes no parameter was tuned on: three lesion
//! shapes, tissue flat and tilted by 10° and 20°, and a lesion larger than one OCT field.

use super::*;
use crate::model::heightfield::{Grid, Heightfield};
use crate::see::camera::sim::SimCamera;
use crate::see::camera::{Distortion, Intrinsics};

/// The OCT's field: 512 A-scans of 14 µm.
const FIELD_MM: f64 = 7.168;

struct Scene {
    /// Tilt of the tissue plane about the x axis, then the y axis (deg).
    tilt_deg: [f64; 2],
    /// The lesion's boundary radius at polar angle `a` (mm, in plane coordinates).
    radius: fn(f64) -> f64,
}

impl Scene {
    /// The plane's in-plane axes and normal (tissue plane through the origin).
    fn axes(&self) -> (DVec3, DVec3, DVec3) {
        let r = DMat3::from_rotation_y(self.tilt_deg[1].to_radians())
            * DMat3::from_rotation_x(self.tilt_deg[0].to_radians());
        (r * DVec3::X, r * DVec3::Y, r * DVec3::Z)
    }

    /// Plane coordinates of the world point `p` on the plane.
    fn plane_coords(&self, p: DVec3) -> [f64; 2] {
        let (u, v, _) = self.axes();
        [p.dot(u), p.dot(v)]
    }

    fn inside(&self, st: [f64; 2]) -> bool {
        st[0].hypot(st[1]) < (self.radius)(st[1].atan2(st[0]))
    }

    /// The frame seen from 300 mm above, looking straight down.
    fn frame(&self, seed: u64) -> (RgbdFrame, DAffine3) {
        let (_, _, n) = self.axes();
        // Heightfield of the plane: n · p = 0.
        let grid = Grid::centered(241, 201, 0.2, [0.0, 0.0]);
        let surface = Heightfield::from_fn(grid, |x, y| (-(n.x * x + n.y * y) / n.z) as f32);
        let lesion = |x: f64, y: f64| {
            let z = -(n.x * x + n.y * y) / n.z;
            self.inside(self.plane_coords(DVec3::new(x, y, z)))
        };
        // A 200 × 160 crop of a colour-aligned stream at fx = 1000 px: 0.3 mm a pixel at 300 mm.
        let cam = SimCamera {
            intrinsics: Intrinsics {
                width: 200,
                height: 160,
                ppx: 99.5,
                ppy: 79.5,
                fx: 1000.0,
                fy: 1000.0,
                model: Distortion::BrownConrady,
                coeffs: [0.0; 5],
            },
            ..Default::default()
        };
        let pose =
            DAffine3::from_translation(DVec3::new(0.0, 0.0, 300.0)) * DAffine3::from_rotation_x(std::f64::consts::PI);
        (cam.render(&surface, &lesion, &pose, seed), pose)
    }

    /// Mean distance of the outline from the true boundary (mm), and the largest distance
    /// of an outline point from the plane.
    fn boundary_error(&self, roi: &Roi) -> (f64, f64) {
        let truth: Vec<[f64; 2]> = (0..4000)
            .map(|k| {
                let a = k as f64 / 4000.0 * std::f64::consts::TAU;
                let r = (self.radius)(a);
                [r * a.cos(), r * a.sin()]
            })
            .collect();
        let (_, _, n) = self.axes();
        let mut off_plane = 0.0f64;
        let mean = roi
            .outline_mm
            .iter()
            .map(|p| {
                off_plane = off_plane.max(p.dot(n).abs());
                let st = self.plane_coords(*p);
                truth
                    .iter()
                    .map(|q| (q[0] - st[0]).hypot(q[1] - st[1]))
                    .fold(f64::INFINITY, f64::min)
            })
            .sum::<f64>()
            / roi.outline_mm.len() as f64;
        (mean, off_plane)
    }

    /// Whether every point of the true lesion (sampled every 0.1 mm) lies in a field.
    fn covered(&self, roi: &Roi) -> bool {
        let (u, v, _) = self.axes();
        (-200..=200).all(|i| {
            (-200..=200).all(|j| {
                let st = [i as f64 * 0.1, j as f64 * 0.1];
                if !self.inside(st) {
                    return true;
                }
                let p = u * st[0] + v * st[1];
                roi.fields.iter().any(|f| {
                    let d = p - f.center_mm;
                    d.dot(f.axes[0]).abs() <= 0.5 * roi.field_mm && d.dot(f.axes[1]).abs() <= 0.5 * roi.field_mm
                })
            })
        })
    }
}

fn scenes() -> Vec<(&'static str, Scene)> {
    vec![
        (
            "disc, flat",
            Scene {
                tilt_deg: [0.0, 0.0],
                radius: |_| 3.0,
            },
        ),
        (
            "ellipse 7 × 4 mm at 30°, tilted 10°",
            Scene {
                tilt_deg: [10.0, 0.0],
                radius: |a| {
                    let b = a - 30f64.to_radians();
                    1.0 / ((b.cos() / 3.5).powi(2) + (b.sin() / 2.0).powi(2)).sqrt()
                },
            },
        ),
        (
            "three lobes, tilted 20° about two axes",
            Scene {
                tilt_deg: [12.0, 16.0],
                radius: |a| 3.0 * (1.0 + 0.25 * (3.0 * a).cos()),
            },
        ),
    ]
}

#[test]
fn the_tinted_lesions_outline_is_within_half_a_millimetre_and_the_fields_cover_it() {
    for (name, s) in scenes() {
        let (frame, pose) = s.frame(11);
        let roi = select(&frame, &pose, &Selection::Tint, FIELD_MM, 1.0).unwrap();
        let (mean, off) = s.boundary_error(&roi);
        let tilt = roi.plane.normal.angle_between(s.axes().2).to_degrees();
        eprintln!(
            "{name}: mean boundary distance {mean:.3} mm, plane off by {tilt:.2}°, {} fields",
            roi.fields.len()
        );
        assert!(mean < 0.5, "{name}: mean boundary distance {mean} mm");
        assert!(
            tilt < 0.5 && off < 0.2,
            "{name}: plane {tilt}° off, outline {off} mm off the plane"
        );
        assert!(s.covered(&roi), "{name}: the fields miss part of the lesion");
    }
}

#[test]
fn a_lesion_larger_than_one_field_gets_several_that_overlap_and_cover_it() {
    let s = Scene {
        tilt_deg: [5.0, 0.0],
        radius: |a| 1.0 / ((a.cos() / 6.0).powi(2) + (a.sin() / 4.5).powi(2)).sqrt(),
    };
    let (frame, pose) = s.frame(12);
    let roi = select(&frame, &pose, &Selection::Tint, FIELD_MM, 1.0).unwrap();
    assert!(
        roi.fields.len() >= 4,
        "{} fields for a 12 × 9 mm lesion",
        roi.fields.len()
    );
    assert!(s.covered(&roi));
    // Neighbouring fields overlap by the stated 1 mm.
    let c0 = roi.fields[0].center_mm;
    let nearest = roi.fields[1..]
        .iter()
        .map(|f| (f.center_mm - c0).length())
        .fold(f64::INFINITY, f64::min);
    assert!((nearest - (FIELD_MM - 1.0)).abs() < 1e-9, "{nearest}");
    // Each field's OCT pose looks along the plane's normal, the tissue 1 mm below its top.
    let t = roi.fields[0].base_from_oct(roi.plane.normal, 1.0);
    assert!((t.transform_vector3(DVec3::Z) - roi.plane.normal).length() < 1e-9);
    assert!(((t.translation - roi.fields[0].center_mm).length() - 1.0).abs() < 1e-9);
}

#[test]
fn a_polygon_in_pixels_selects_what_it_encloses_and_bad_selections_are_errors() {
    let s = &scenes()[0].1;
    let (frame, pose) = s.frame(13);
    // The square of pixels 80..120 × 60..100: 12 × 12 mm at 0.3 mm a pixel.
    let sq = Selection::Polygon(vec![[79.5, 59.5], [119.5, 59.5], [119.5, 99.5], [79.5, 99.5]]);
    let roi = select(&frame, &pose, &sq, FIELD_MM, 1.0).unwrap();
    assert_eq!(roi.mask.iter().filter(|m| **m).count(), 40 * 40);
    assert!(select(
        &frame,
        &pose,
        &Selection::Polygon(vec![[0.0, 0.0], [1.0, 1.0]]),
        FIELD_MM,
        1.0
    )
    .is_err());
    let e = select(&frame, &pose, &Selection::Tint, FIELD_MM, 8.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("overlap"), "{e}");
}
