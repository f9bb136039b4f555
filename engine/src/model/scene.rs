//! Objectives, constraints, uneven surfaces and the region of interest (SPEC §4).
//!
//! A [`Scene`] is everything the planner and the metrics need besides the current surface:
//! the initial surface `z0`, the objective (target heightfield) `t`, the constraint
//! heightfield `c` (`-inf` where there is no critical structure) and the ROI mask.

use crate::model::heightfield::{Grid, Heightfield};
use crate::rng::Rng;
use parry3d::math::{Pose, Vector};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{Ball, TriMesh};
use rand::Rng as _;
use rand_distr::StandardNormal;

/// A critical structure below the surface.
#[derive(Clone, Debug)]
pub enum Structure {
    /// A sphere (e.g. the paper's 3.175 mm OD ball bearing).
    Sphere {
        /// Centre (mm, tissue frame).
        center_mm: [f64; 3],
        /// Radius (mm).
        radius_mm: f64,
    },
    /// A closed triangle mesh (vertices in mm, tissue frame).
    Mesh {
        /// Where it came from, for messages.
        name: String,
        /// The mesh.
        mesh: Box<TriMesh>,
    },
}

impl Structure {
    /// Height of the structure's top surface above the lateral point `(x, y)`, if any:
    /// a ray cast straight down from above `z_from` (parry3d).
    pub fn top_mm(&self, x_mm: f64, y_mm: f64, z_from: f64) -> Option<f64> {
        let origin = Vector::new(x_mm as f32, y_mm as f32, z_from as f32);
        let ray = Ray::new(origin, Vector::new(0.0, 0.0, -1.0));
        let max_toi = 1.0e4;
        let toi = match self {
            Structure::Sphere {
                center_mm: c,
                radius_mm,
            } => {
                let pose = Pose::translation(c[0] as f32, c[1] as f32, c[2] as f32);
                Ball::new(*radius_mm as f32).cast_ray(&pose, &ray, max_toi, true)
            }
            Structure::Mesh { mesh, .. } => mesh.cast_ray(&Pose::IDENTITY, &ray, max_toi, true),
        }?;
        Some(z_from - toi as f64)
    }

    /// The structure moved by the rigid transform `b_from_a` (mm): from the frame it is
    /// given in (a) to frame b. A mesh that no longer builds (it cannot: the transform is
    /// rigid) keeps its vertices.
    pub fn transformed(&self, b_from_a: &glam::DAffine3) -> Structure {
        match self {
            Structure::Sphere { center_mm, radius_mm } => Structure::Sphere {
                center_mm: b_from_a
                    .transform_point3(glam::DVec3::from_array(*center_mm))
                    .to_array(),
                radius_mm: *radius_mm,
            },
            Structure::Mesh { name, mesh } => {
                let verts: Vec<Vector> = mesh
                    .vertices()
                    .iter()
                    .map(|v| {
                        let p = b_from_a.transform_point3(glam::DVec3::new(v.x as f64, v.y as f64, v.z as f64));
                        Vector::new(p.x as f32, p.y as f32, p.z as f32)
                    })
                    .collect();
                let moved = TriMesh::new(verts, mesh.indices().to_vec())
                    .map(Box::new)
                    .unwrap_or_else(|_| mesh.clone());
                Structure::Mesh {
                    name: name.clone(),
                    mesh: moved,
                }
            }
        }
    }

    /// Highest point of the structure (mm).
    pub fn z_max_mm(&self) -> f64 {
        match self {
            Structure::Sphere { center_mm, radius_mm } => center_mm[2] + radius_mm,
            Structure::Mesh { mesh, .. } => mesh
                .vertices()
                .iter()
                .map(|v| v.z as f64)
                .fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// The constraint heightfield: top of every structure plus `margin_mm`; `-inf` elsewhere.
pub fn constraint_from_structures(grid: &Grid, structures: &[Structure], margin_mm: f64) -> Vec<f32> {
    let mut c = vec![f32::NEG_INFINITY; grid.len()];
    if structures.is_empty() {
        return c;
    }
    let z_from = structures
        .iter()
        .map(Structure::z_max_mm)
        .fold(f64::NEG_INFINITY, f64::max)
        + 1.0;
    for iy in 0..grid.ny {
        for ix in 0..grid.nx {
            let (x, y) = (grid.x_mm(ix), grid.y_mm(iy));
            for s in structures {
                if let Some(top) = s.top_mm(x, y, z_from) {
                    let i = grid.index(ix, iy);
                    c[i] = c[i].max((top + margin_mm) as f32);
                }
            }
        }
    }
    c
}

/// A seeded smooth random surface with the given RMS amplitude and correlation length,
/// mean zero (white noise blurred by a Gaussian of standard deviation `correlation_mm`).
pub fn uneven_surface(grid: Grid, amplitude_mm: f64, correlation_mm: f64, rng: &mut Rng) -> Heightfield {
    let n = grid.len();
    let noise: Vec<f64> = (0..n).map(|_| rng.sample::<f64, _>(StandardNormal)).collect();
    let sigma = (correlation_mm / grid.spacing_mm).max(0.5);
    let radius = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let (nx, ny) = (grid.nx as isize, grid.ny as isize);
    let blur = |src: &[f64], along_x: bool| -> Vec<f64> {
        let mut out = vec![0.0; n];
        for iy in 0..ny {
            for ix in 0..nx {
                let (mut acc, mut wsum) = (0.0, 0.0);
                for (k, w) in (-radius..=radius).zip(&kernel) {
                    let (jx, jy) = if along_x { (ix + k, iy) } else { (ix, iy + k) };
                    if jx < 0 || jy < 0 || jx >= nx || jy >= ny {
                        continue;
                    }
                    acc += w * src[(jy * nx + jx) as usize];
                    wsum += w;
                }
                out[(iy * nx + ix) as usize] = acc / wsum;
            }
        }
        out
    };
    let smooth = blur(&blur(&noise, true), false);
    let mean = smooth.iter().sum::<f64>() / n as f64;
    let rms = (smooth.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64).sqrt();
    let scale = if rms > 0.0 { amplitude_mm / rms } else { 0.0 };
    Heightfield {
        grid,
        z_mm: smooth.iter().map(|v| ((v - mean) * scale) as f32).collect(),
    }
}

/// The target of an axis-aligned rectangular well: `z0 - depth` inside, `z0` outside.
pub fn rect_well(z0: &Heightfield, center_mm: [f64; 2], size_mm: [f64; 2], depth_mm: f64) -> Vec<f32> {
    let g = &z0.grid;
    let (hx, hy) = (0.5 * size_mm[0], 0.5 * size_mm[1]);
    let mut t = z0.z_mm.clone();
    for iy in 0..g.ny {
        for ix in 0..g.nx {
            let (dx, dy) = (g.x_mm(ix) - center_mm[0], g.y_mm(iy) - center_mm[1]);
            if dx.abs() < hx && dy.abs() < hy {
                t[g.index(ix, iy)] -= depth_mm as f32;
            }
        }
    }
    t
}

/// A closed irregular outline in XY: a periodic Catmull–Rom spline through `knots` points
/// at equal angles around `center_mm`, radii `mean_radius_mm * (1 + jitter * U(-1, 1))`
/// (seeded). Returns the outline as a dense polygon.
pub fn spline_outline(
    center_mm: [f64; 2],
    mean_radius_mm: f64,
    jitter: f64,
    knots: usize,
    rng: &mut Rng,
) -> Vec<[f64; 2]> {
    let pts: Vec<[f64; 2]> = (0..knots)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / knots as f64;
            let r = mean_radius_mm * (1.0 + jitter * rng.random_range(-1.0..=1.0));
            [center_mm[0] + r * a.cos(), center_mm[1] + r * a.sin()]
        })
        .collect();
    let per_seg = 32;
    let mut poly = Vec::with_capacity(knots * per_seg);
    for k in 0..knots {
        let p0 = pts[(k + knots - 1) % knots];
        let p1 = pts[k];
        let p2 = pts[(k + 1) % knots];
        let p3 = pts[(k + 2) % knots];
        for j in 0..per_seg {
            let t = j as f64 / per_seg as f64;
            let (t2, t3) = (t * t, t * t * t);
            let f = |a: f64, b: f64, c: f64, d: f64| {
                0.5 * (2.0 * b
                    + (-a + c) * t
                    + (2.0 * a - 5.0 * b + 4.0 * c - d) * t2
                    + (-a + 3.0 * b - 3.0 * c + d) * t3)
            };
            poly.push([f(p0[0], p1[0], p2[0], p3[0]), f(p0[1], p1[1], p2[1], p3[1])]);
        }
    }
    poly
}

/// Even–odd point-in-polygon test.
pub fn inside_polygon(poly: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let n = poly.len();
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > y) != (b[1] > y) && x < (b[0] - a[0]) * (y - a[1]) / (b[1] - a[1]) + a[0] {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// The target of a tumour with the given outline: `z0 - depth` inside, `z0` outside.
pub fn polygon_target(z0: &Heightfield, poly: &[[f64; 2]], depth_mm: f64) -> Vec<f32> {
    let g = &z0.grid;
    let mut t = z0.z_mm.clone();
    for iy in 0..g.ny {
        for ix in 0..g.nx {
            if inside_polygon(poly, g.x_mm(ix), g.y_mm(iy)) {
                t[g.index(ix, iy)] -= depth_mm as f32;
            }
        }
    }
    t
}

/// ROI mask: the objective's footprint (cells where `t < z0`) dilated by `margin_mm`.
pub fn roi_from_objective(z0: &Heightfield, target: &[f32], margin_mm: f64) -> Vec<f32> {
    let g = &z0.grid;
    let r = (margin_mm / g.spacing_mm).floor() as isize;
    let r2 = (margin_mm / g.spacing_mm).powi(2) + 1e-9;
    let mut roi = vec![0.0f32; g.len()];
    let (nx, ny) = (g.nx as isize, g.ny as isize);
    for iy in 0..ny {
        for ix in 0..nx {
            let i = (iy * nx + ix) as usize;
            if target[i] >= z0.z_mm[i] {
                continue;
            }
            for dy in -r..=r {
                for dx in -r..=r {
                    let (jx, jy) = (ix + dx, iy + dy);
                    if jx >= 0 && jy >= 0 && jx < nx && jy < ny && ((dx * dx + dy * dy) as f64) <= r2 {
                        roi[(jy * nx + jx) as usize] = 1.0;
                    }
                }
            }
        }
    }
    roi
}

/// ROI mask of an explicit rectangle `[xmin, ymin, xmax, ymax]`.
pub fn roi_rect(grid: &Grid, rect_mm: [f64; 4]) -> Vec<f32> {
    let mut roi = vec![0.0f32; grid.len()];
    for iy in 0..grid.ny {
        for ix in 0..grid.nx {
            let (x, y) = (grid.x_mm(ix), grid.y_mm(iy));
            if x >= rect_mm[0] && x <= rect_mm[2] && y >= rect_mm[1] && y <= rect_mm[3] {
                roi[grid.index(ix, iy)] = 1.0;
            }
        }
    }
    roi
}

/// Everything fixed about a resection besides the current surface.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Initial surface.
    pub z0: Heightfield,
    /// Objective heightfield `t` (≤ z0; raised to the constraint where that is higher).
    pub target: Vec<f32>,
    /// Constraint heightfield `c` (`-inf` where no structure lies beneath).
    pub constraint: Vec<f32>,
    /// ROI mask, 1 inside, 0 outside.
    pub roi: Vec<f32>,
    /// Objective outline for plots (polygon in mm), if the objective has one.
    pub outline_mm: Vec<[f64; 2]>,
}

impl Scene {
    /// Assembles a scene: raises the objective to the constraint where the constraint is
    /// higher (SPEC §4) and never above the initial surface.
    pub fn new(
        z0: Heightfield,
        mut target: Vec<f32>,
        constraint: Vec<f32>,
        roi: Vec<f32>,
        outline_mm: Vec<[f64; 2]>,
    ) -> Self {
        for ((t, &c), &z) in target.iter_mut().zip(&constraint).zip(&z0.z_mm) {
            *t = t.max(c).min(z);
        }
        Scene {
            z0,
            target,
            constraint,
            roi,
            outline_mm,
        }
    }
    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.z0.grid
    }
    /// Number of ROI cells.
    pub fn roi_cells(&self) -> usize {
        self.roi.iter().filter(|&&w| w > 0.0).count()
    }
    /// Cells where the initial surface already lies below the constraint.
    pub fn initial_violations(&self) -> usize {
        self.z0.z_mm.iter().zip(&self.constraint).filter(|(z, c)| z < c).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_for;

    #[test]
    fn sphere_top_is_found_by_ray_cast() {
        let s = Structure::Sphere {
            center_mm: [0.5, -0.25, -2.0],
            radius_mm: 1.5,
        };
        let top = s.top_mm(0.5, -0.25, 5.0).unwrap();
        assert!((top - -0.5).abs() < 1e-4, "{top}");
        // 1 mm off-centre: z = c + sqrt(r^2 - 1).
        let off = s.top_mm(1.5, -0.25, 5.0).unwrap();
        assert!((off - (-2.0 + (1.5f64 * 1.5 - 1.0).sqrt())).abs() < 1e-4);
        assert!(s.top_mm(2.1, -0.25, 5.0).is_none());
    }

    #[test]
    fn mesh_top_matches_the_sphere_it_approximates_roughly() {
        // A unit cube mesh: top at z = 0.5 over its footprint.
        let v = |x: f32, y: f32, z: f32| Vector::new(x, y, z);
        let verts = vec![
            v(-0.5, -0.5, -0.5),
            v(0.5, -0.5, -0.5),
            v(0.5, 0.5, -0.5),
            v(-0.5, 0.5, -0.5),
            v(-0.5, -0.5, 0.5),
            v(0.5, -0.5, 0.5),
            v(0.5, 0.5, 0.5),
            v(-0.5, 0.5, 0.5),
        ];
        let idx = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        let s = Structure::Mesh {
            name: "cube".into(),
            mesh: Box::new(TriMesh::new(verts, idx).unwrap()),
        };
        assert!((s.top_mm(0.1, 0.2, 3.0).unwrap() - 0.5).abs() < 1e-5);
        assert!(s.top_mm(0.7, 0.0, 3.0).is_none());
        let g = Grid::centered(11, 11, 0.2, [0.0, 0.0]);
        let c = constraint_from_structures(&g, &[s], 0.2);
        assert!((c[g.index(5, 5)] - 0.7).abs() < 1e-5);
        assert_eq!(c[g.index(0, 0)], f32::NEG_INFINITY);
    }

    #[test]
    fn uneven_surface_has_requested_rms_and_zero_mean_and_is_seeded() {
        let g = Grid::centered(64, 64, 0.1, [0.0, 0.0]);
        let a = uneven_surface(g, 0.1, 1.0, &mut rng_for(3, "surface", 0));
        let b = uneven_surface(g, 0.1, 1.0, &mut rng_for(3, "surface", 0));
        assert_eq!(a, b);
        let n = a.z_mm.len() as f64;
        let mean = a.z_mm.iter().map(|&z| z as f64).sum::<f64>() / n;
        let rms = (a.z_mm.iter().map(|&z| (z as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!(mean.abs() < 1e-6 && (rms - 0.1).abs() < 1e-5);
        // Smooth: neighbouring cells differ far less than the amplitude.
        let max_step = a
            .z_mm
            .chunks(64)
            .flat_map(|row| row.windows(2).map(|w| (w[1] - w[0]).abs()))
            .fold(0.0f32, f32::max);
        assert!(max_step < 0.05, "{max_step}");
    }

    #[test]
    fn spline_outline_is_closed_around_the_centre_with_jittered_radius() {
        let poly = spline_outline([1.0, 2.0], 1.5, 0.2, 8, &mut rng_for(9, "tumour", 0));
        assert!(inside_polygon(&poly, 1.0, 2.0));
        assert!(!inside_polygon(&poly, 1.0 + 1.5 * 1.3, 2.0));
        for p in &poly {
            let r = ((p[0] - 1.0).powi(2) + (p[1] - 2.0).powi(2)).sqrt();
            assert!(r > 1.5 * 0.7 && r < 1.5 * 1.3, "{r}");
        }
    }

    #[test]
    fn roi_is_the_objective_dilated_by_the_margin() {
        let g = Grid::centered(101, 101, 0.1, [0.0, 0.0]);
        let z0 = Heightfield::flat(g, 0.0);
        let t = rect_well(&z0, [0.0, 0.0], [2.0, 2.0], 1.0);
        let roi = roi_from_objective(&z0, &t, 1.0);
        // Well cells |x| < 1 → 19 columns (x = -0.9 .. 0.9); ROI reaches 1 mm further.
        let inside =
            |x: f64, y: f64| roi[g.index(((x + 5.0) / 0.1).round() as usize, ((y + 5.0) / 0.1).round() as usize)] > 0.0;
        assert!(inside(1.9, 0.0) && !inside(2.0, 0.0));
        assert!(!inside(1.9, 1.9), "corners are rounded");
        let wells = t.iter().filter(|&&v| v < 0.0).count();
        assert_eq!(wells, 19 * 19);
    }

    #[test]
    fn objective_is_raised_to_the_constraint() {
        let g = Grid::centered(5, 5, 0.1, [0.0, 0.0]);
        let z0 = Heightfield::flat(g, 0.0);
        let t = vec![-2.0f32; 25];
        let mut c = vec![f32::NEG_INFINITY; 25];
        c[12] = -0.3;
        c[13] = 0.5;
        let s = Scene::new(z0, t, c, vec![1.0; 25], vec![]);
        assert_eq!(s.target[12], -0.3);
        assert_eq!(s.target[13], 0.0);
        assert_eq!(s.target[0], -2.0);
        assert_eq!(s.initial_violations(), 1);
    }
}
