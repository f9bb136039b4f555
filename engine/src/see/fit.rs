//! LTI parameter regression (SPEC §9, paper §II-D, Table II): Levenberg–Marquardt fits
//! (the `levenberg-marquardt` crate) of the super-Gaussian crater model and of the
//! Gaussian baseline to a crater's point cloud.
//!
//! Model (SPEC §2, the reference code's form): a point at lateral `(x, y)` lies at height
//! `z = base − A · max(0, E · exp(−(r² / (2σ²))^P) − φ)`, `r² = (x − μx)² + (y − μy)²`, with
//! the shot energy `E` and threshold `φ` known. Fitted: `A, σ, P, μx, μy, base` (P free),
//! the same without P (P fixed), and the Gaussian (P = 1).
//!
//! Procedure, written down:
//! - Initial guess from the cloud itself: base = median height of the outer half of the
//!   points' radii about the deepest-weighted centroid; centre = centroid of the points
//!   weighted by their depth below the base; σ from the area deeper than half the maximum
//!   depth; A from the maximum depth.
//! - Only points within `2σ` of the current centre enter the fit (the paper's circular
//!   region); the selection is renewed after each fit until it stops changing (at most 5).
//! - σ and P are fitted as logarithms (positive); P free is started from several values
//!   (1, 3, 8, 20) and the lowest residual wins, because the flat-bottomed model's cost
//!   has shallow valleys in P. The Jacobian is by central differences (the model has a
//!   kink at the crater's edge).
//! - RMSE is over the points the final fit used.

use crate::error::{EngineError, Result};
use crate::model::lti::LtiParams;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::storage::Owned;
use nalgebra::{DMatrix, DVector, Dyn};
use serde::Serialize;

/// One fitted crater model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CraterFit {
    /// A (mm/J).
    pub a_mm_per_j: f64,
    /// σ (mm).
    pub sigma_mm: f64,
    /// P (1 for the Gaussian).
    pub p: f64,
    /// Centre `[x, y]` (mm).
    pub center_mm: [f64; 2],
    /// Height of the untouched surface (mm).
    pub base_mm: f64,
    /// RMSE over the points used (mm).
    pub rmse_mm: f64,
    /// Points used (within 2σ of the centre).
    pub points: usize,
}

/// What P does in a fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PMode {
    /// Fitted.
    Free,
    /// Held at this value.
    Fixed(f64),
}

/// Model height at `(x, y)`.
pub fn model_z(f: &CraterFit, energy_j: f64, phi_j: f64, x: f64, y: f64) -> f64 {
    let r2 = (x - f.center_mm[0]).powi(2) + (y - f.center_mm[1]).powi(2);
    let u = (r2 / (2.0 * f.sigma_mm * f.sigma_mm)).powf(f.p);
    f.base_mm - f.a_mm_per_j * (energy_j * (-u).exp() - phi_j).max(0.0)
}

struct Problem<'a> {
    pts: &'a [[f64; 3]],
    energy_j: f64,
    phi_j: f64,
    p_fixed: Option<f64>,
    x: DVector<f64>,
}

impl Problem<'_> {
    /// Parameters: [A, ln σ, μx, μy, base, (ln P)].
    fn unpack(&self, x: &DVector<f64>) -> CraterFit {
        CraterFit {
            a_mm_per_j: x[0],
            sigma_mm: x[1].exp(),
            center_mm: [x[2], x[3]],
            base_mm: x[4],
            p: self.p_fixed.unwrap_or_else(|| x[5].exp()),
            rmse_mm: 0.0,
            points: 0,
        }
    }
    fn res_at(&self, x: &DVector<f64>) -> DVector<f64> {
        let f = self.unpack(x);
        DVector::from_iterator(
            self.pts.len(),
            self.pts
                .iter()
                .map(|p| model_z(&f, self.energy_j, self.phi_j, p[0], p[1]) - p[2]),
        )
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;
    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
    }
    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }
    fn residuals(&self) -> Option<DVector<f64>> {
        let r = self.res_at(&self.x);
        r.iter().all(|v| v.is_finite()).then_some(r)
    }
    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let n = self.x.len();
        let mut j = DMatrix::zeros(self.pts.len(), n);
        for k in 0..n {
            let h = 1e-6 * self.x[k].abs().max(1e-3);
            let (mut a, mut b) = (self.x.clone(), self.x.clone());
            a[k] += h;
            b[k] -= h;
            let col = (self.res_at(&a) - self.res_at(&b)) / (2.0 * h);
            j.set_column(k, &col);
        }
        j.iter().all(|v| v.is_finite()).then_some(j)
    }
}

fn median(v: &mut [f64]) -> f64 {
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1
}

fn initial_guess(pts: &[[f64; 3]], energy_j: f64, phi_j: f64) -> Option<CraterFit> {
    let n = pts.len();
    let c0 = pts
        .iter()
        .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n as f64, a[1] + p[1] / n as f64]);
    let mut rr: Vec<f64> = pts.iter().map(|p| (p[0] - c0[0]).hypot(p[1] - c0[1])).collect();
    let r_med = median(&mut rr.clone());
    let mut outer: Vec<f64> = pts
        .iter()
        .zip(&rr)
        .filter(|(_, r)| **r >= r_med)
        .map(|(p, _)| p[2])
        .collect();
    let base = median(&mut outer);
    let depth: Vec<f64> = pts.iter().map(|p| (base - p[2]).max(0.0)).collect();
    let dmax = depth.iter().cloned().fold(0.0, f64::max);
    if dmax <= 0.0 {
        return None;
    }
    // Centre: weighted by depth beyond half the maximum (robust to rim noise).
    let (mut w, mut cx, mut cy, mut cnt) = (0.0, 0.0, 0.0, 0usize);
    for (p, d) in pts.iter().zip(&depth) {
        if *d > 0.5 * dmax {
            w += d;
            cx += d * p[0];
            cy += d * p[1];
            cnt += 1;
        }
    }
    let c = [cx / w, cy / w];
    // Area deeper than half max → radius; the point density from the cloud's extent.
    rr.iter_mut()
        .zip(pts)
        .for_each(|(r, p)| *r = (p[0] - c[0]).hypot(p[1] - c[1]));
    let mut rs: Vec<f64> = rr
        .iter()
        .zip(&depth)
        .filter(|(_, d)| **d > 0.5 * dmax)
        .map(|(r, _)| *r)
        .collect();
    rs.sort_by(f64::total_cmp);
    let r_half = rs.get((rs.len() * 9) / 10).copied().unwrap_or(0.1).max(1e-3);
    let _ = cnt;
    Some(CraterFit {
        a_mm_per_j: dmax / (energy_j - phi_j).max(1e-6),
        sigma_mm: r_half / 1.4,
        p: 1.0,
        center_mm: c,
        base_mm: base,
        rmse_mm: 0.0,
        points: 0,
    })
}

fn lm_once(pts: &[[f64; 3]], energy_j: f64, phi_j: f64, start: &CraterFit, mode: PMode) -> CraterFit {
    let mut x = vec![
        start.a_mm_per_j,
        start.sigma_mm.ln(),
        start.center_mm[0],
        start.center_mm[1],
        start.base_mm,
    ];
    let p_fixed = match mode {
        PMode::Free => {
            x.push(start.p.ln());
            None
        }
        PMode::Fixed(p) => Some(p),
    };
    let prob = Problem {
        pts,
        energy_j,
        phi_j,
        p_fixed,
        x: DVector::from_vec(x),
    };
    let (prob, _report) = LevenbergMarquardt::new().with_patience(200).minimize(prob);
    let mut f = prob.unpack(&prob.x);
    let r = prob.res_at(&prob.x);
    f.rmse_mm = (r.iter().map(|v| v * v).sum::<f64>() / r.len().max(1) as f64).sqrt();
    f.points = pts.len();
    f
}

/// Fits one crater. `energy_j` is the shot's energy, `phi_j` the threshold (SPEC §2).
/// `source` names the cloud in errors.
pub fn fit_crater(pts: &[[f64; 3]], energy_j: f64, phi_j: f64, mode: PMode, source: &str) -> Result<CraterFit> {
    let bad = |field: &str, value: String, reason: &str| EngineError::InvalidField {
        path: source.to_string(),
        field: field.to_string(),
        value,
        reason: reason.to_string(),
    };
    if let Some((i, p)) = pts.iter().enumerate().find(|(_, p)| p.iter().any(|v| !v.is_finite())) {
        return Err(bad(
            &format!("point {i}"),
            format!("{p:?}"),
            "coordinates must be finite",
        ));
    }
    if pts.len() < 20 {
        return Err(bad(
            "points",
            pts.len().to_string(),
            "a crater fit needs at least 20 points",
        ));
    }
    if !(energy_j.is_finite() && phi_j.is_finite() && energy_j > phi_j && phi_j >= 0.0) {
        return Err(bad(
            "energy_j",
            format!("{energy_j} (phi {phi_j})"),
            "the shot energy must exceed the threshold phi",
        ));
    }
    if let PMode::Fixed(p) = mode {
        if !(p.is_finite() && p > 0.0 && p <= 100.0) {
            return Err(bad("p", p.to_string(), "a fixed P must be in (0, 100]"));
        }
    }
    let g0 = initial_guess(pts, energy_j, phi_j).ok_or_else(|| {
        bad(
            "points",
            format!("{} points", pts.len()),
            "no crater: no point lies below the surface",
        )
    })?;
    let starts: Vec<f64> = match mode {
        PMode::Free => vec![1.0, 3.0, 8.0, 20.0],
        PMode::Fixed(p) => vec![p],
    };
    let mut best: Option<CraterFit> = None;
    for p0 in starts {
        let mut cur = CraterFit { p: p0, ..g0 };
        let mut sel_prev: Vec<usize> = Vec::new();
        for _ in 0..5 {
            let r_lim = 2.0 * cur.sigma_mm;
            let sel: Vec<usize> = (0..pts.len())
                .filter(|&i| (pts[i][0] - cur.center_mm[0]).hypot(pts[i][1] - cur.center_mm[1]) <= r_lim)
                .collect();
            if sel.len() < 10 {
                break;
            }
            let sub: Vec<[f64; 3]> = sel.iter().map(|&i| pts[i]).collect();
            let f = lm_once(&sub, energy_j, phi_j, &cur, mode);
            if !(f.sigma_mm.is_finite() && f.a_mm_per_j.is_finite() && f.p.is_finite()) {
                break;
            }
            cur = f;
            if sel == sel_prev {
                break;
            }
            sel_prev = sel;
        }
        if cur.points > 0 && best.is_none_or(|b| cur.rmse_mm < b.rmse_mm) {
            best = Some(cur);
        }
    }
    best.ok_or_else(|| {
        bad(
            "points",
            format!("{} points", pts.len()),
            "the fit did not converge on this cloud",
        )
    })
}

/// A synthetic crater point cloud on a lateral grid of `pitch_mm` over `±half_mm` about
/// `center_mm`, from the model with `lti` and `energy_j`, plus seeded normal noise of
/// `noise_mm` on z: the test-bench for the fit.
pub fn synth_crater(
    lti: &LtiParams,
    energy_j: f64,
    center_mm: [f64; 2],
    half_mm: f64,
    pitch_mm: f64,
    noise_mm: f64,
    seed: u64,
) -> Vec<[f64; 3]> {
    use rand::Rng as _;
    use rand_distr::StandardNormal;
    let mut rng = crate::rng::rng_for(seed, "synth-crater", 0);
    let n = (2.0 * half_mm / pitch_mm).round() as i64;
    let mut out = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let x = center_mm[0] - half_mm + i as f64 * pitch_mm;
            let y = center_mm[1] - half_mm + j as f64 * pitch_mm;
            let r = (x - center_mm[0]).hypot(y - center_mm[1]);
            let z = -lti.depth_mm(r, energy_j) + noise_mm * rng.sample::<f64, _>(StandardNormal);
            out.push([x, y, z]);
        }
    }
    out
}

/// One row of the Table II–shaped report.
#[derive(Clone, Debug, Serialize)]
pub struct TableRow {
    /// Where the crater came from.
    pub source: String,
    /// Shot energy (J).
    pub energy_j: f64,
    /// Super-Gaussian fit with P free.
    pub free: CraterFit,
    /// Super-Gaussian fit with P fixed.
    pub fixed: CraterFit,
    /// Gaussian fit (P = 1).
    pub gaussian: CraterFit,
}

/// Fits every crater free, then with P fixed at `p_fixed` (or, if `None`, at the mean of
/// the free fits, as the paper does), and as a Gaussian.
pub fn fit_table(
    craters: &[(String, f64, Vec<[f64; 3]>)],
    phi_j: f64,
    p_fixed: Option<f64>,
) -> Result<(Vec<TableRow>, f64)> {
    let free: Vec<CraterFit> = craters
        .iter()
        .map(|(s, e, pts)| fit_crater(pts, *e, phi_j, PMode::Free, s))
        .collect::<Result<_>>()?;
    let p_fix = p_fixed.unwrap_or_else(|| free.iter().map(|f| f.p).sum::<f64>() / free.len().max(1) as f64);
    let mut rows = Vec::new();
    for ((s, e, pts), fr) in craters.iter().zip(free) {
        rows.push(TableRow {
            source: s.clone(),
            energy_j: *e,
            free: fr,
            fixed: fit_crater(pts, *e, phi_j, PMode::Fixed(p_fix), s)?,
            gaussian: fit_crater(pts, *e, phi_j, PMode::Fixed(1.0), s)?,
        });
    }
    Ok((rows, p_fix))
}

pub use crate::input::MAX_CLOUD_POINTS;

/// Largest point-cloud CSV file: 1 GB, room for [`MAX_CLOUD_POINTS`] rows of three numbers
/// written with full f64 precision (~75 bytes a row) plus a header and comments.
pub const MAX_CLOUD_CSV_BYTES: u64 = 1_000_000_000;

/// Longest CSV line accepted (bytes); three numbers need under 100.
const MAX_CSV_LINE_BYTES: usize = 4096;

const NPY_CLOUD: crate::input::npy::Expect = crate::input::npy::Expect {
    what: "a point cloud (N×3)",
    ndim: 2,
    dtypes: &["f4", "f8"],
    max_elements: 3 * MAX_CLOUD_POINTS as u64,
};

/// A CSV cloud, read line by line: the file's length is checked against
/// [`MAX_CLOUD_CSV_BYTES`] first, every line against [`MAX_CSV_LINE_BYTES`], and the rows
/// against [`MAX_CLOUD_POINTS`].
fn read_cloud_csv(path: &std::path::Path) -> Result<Vec<[f64; 3]>> {
    use std::io::{BufRead, Read};
    let arr_err = |m: String| EngineError::Array {
        path: path.to_path_buf(),
        message: m,
    };
    let f = std::fs::File::open(path).map_err(|e| arr_err(format!("cannot read: {e}")))?;
    let len = f.metadata().map_err(|e| arr_err(format!("cannot read: {e}")))?.len();
    if len > MAX_CLOUD_CSV_BYTES {
        return Err(EngineError::FileTooLarge {
            path: path.to_path_buf(),
            what: "a point-cloud CSV",
            size: len,
            at_least: false,
            limit: MAX_CLOUD_CSV_BYTES,
        });
    }
    let mut r = std::io::BufReader::new(f.take(MAX_CLOUD_CSV_BYTES + 1));
    let mut pts = Vec::new();
    let mut line = Vec::new();
    let mut offset = 0u64;
    for ln in 1.. {
        line.clear();
        let n = (&mut r)
            .take(MAX_CSV_LINE_BYTES as u64 + 1)
            .read_until(b'\n', &mut line)
            .map_err(|e| arr_err(format!("cannot read: {e}")))?;
        if n == 0 {
            break;
        }
        offset += n as u64;
        if offset > MAX_CLOUD_CSV_BYTES {
            return Err(EngineError::FileTooLarge {
                path: path.to_path_buf(),
                what: "a point-cloud CSV",
                size: offset,
                at_least: true,
                limit: MAX_CLOUD_CSV_BYTES,
            });
        }
        if line.len() > MAX_CSV_LINE_BYTES {
            return Err(EngineError::InvalidField {
                path: path.display().to_string(),
                field: format!("line {ln}"),
                value: format!("{:?}…", String::from_utf8_lossy(&line[..60])),
                reason: format!("longer than {MAX_CSV_LINE_BYTES} bytes: each row must be three numbers x, y, z (mm)"),
            });
        }
        let text = String::from_utf8_lossy(&line);
        let t = text.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let cells: Vec<&str> = t.split([',', ';', '\t', ' ']).filter(|c| !c.is_empty()).collect();
        let nums: Vec<Option<f64>> = cells.iter().map(|c| c.parse::<f64>().ok()).collect();
        if pts.is_empty() && nums.iter().any(|n| n.is_none()) {
            continue; // header
        }
        match nums[..] {
            [Some(x), Some(y), Some(z)] => {
                if pts.len() == MAX_CLOUD_POINTS {
                    return Err(arr_err(format!(
                        "line {ln}: more than the ceiling of {MAX_CLOUD_POINTS} points for a point cloud"
                    )));
                }
                pts.push([x, y, z]);
            }
            _ => {
                return Err(EngineError::InvalidField {
                    path: path.display().to_string(),
                    field: format!("line {ln}"),
                    value: t.chars().take(200).collect(),
                    reason: "each row must be three numbers x, y, z (mm)".into(),
                })
            }
        }
    }
    Ok(pts)
}

/// Reads a crater point cloud: a `.csv` of `x,y,z` rows (mm; a header line and `#`
/// comments are allowed) or a 2-D `.npy` (f32/f64) of shape `(N, 3)`. Both are bounded:
/// see [`MAX_CLOUD_POINTS`].
pub fn read_cloud(path: &std::path::Path) -> Result<Vec<[f64; 3]>> {
    let arr_err = |m: String| EngineError::Array {
        path: path.to_path_buf(),
        message: m,
    };
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let pts: Vec<[f64; 3]> = match ext.as_str() {
        "npy" => {
            let h = crate::input::npy::read_header(path)?;
            if h.shape.len() == 2 && h.shape[1] != 3 {
                return Err(EngineError::InvalidField {
                    path: path.display().to_string(),
                    field: "shape".into(),
                    value: h.shape_text(),
                    reason: "a point cloud is an N×3 array of x, y, z (mm)".into(),
                });
            }
            let raw = crate::input::npy::read(path, &NPY_CLOUD, |v| v)?;
            raw.data.chunks_exact(3).map(|r| [r[0], r[1], r[2]]).collect()
        }
        "csv" | "txt" => read_cloud_csv(path)?,
        _ => return Err(arr_err("not a point cloud: expected .csv or .npy".into())),
    };
    if pts.is_empty() {
        return Err(arr_err("the point cloud is empty".into()));
    }
    Ok(pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lti(a: f64, s: f64, p: f64) -> LtiParams {
        LtiParams {
            a_mm_per_j: a,
            sigma_mm: s,
            p,
            ..LtiParams::default()
        }
    }

    #[test]
    fn known_craters_are_recovered_with_noise() {
        // (A, σ, P, E): paper-like deep craters and a shallow one, off-centre, 0.02 mm noise.
        for (k, &(a, s, p, e)) in [
            (0.334, 0.473, 12.73, 6.75),
            (0.30, 0.52, 6.0, 9.31),
            (0.36, 0.43, 18.0, 8.29),
        ]
        .iter()
        .enumerate()
        {
            let l = lti(a, s, p);
            let pts = synth_crater(&l, e, [0.31, -0.17], 1.2, 0.03, 0.02, k as u64 + 1);
            let f = fit_crater(&pts, e, l.phi_j, PMode::Free, "synthetic").unwrap();
            assert!((f.a_mm_per_j / a - 1.0).abs() < 0.03, "A {} vs {a}", f.a_mm_per_j);
            assert!((f.sigma_mm / s - 1.0).abs() < 0.03, "σ {} vs {s}", f.sigma_mm);
            assert!((f.p / p - 1.0).abs() < 0.15, "P {} vs {p}", f.p);
            assert!((f.center_mm[0] - 0.31).abs() < 0.02 && (f.center_mm[1] + 0.17).abs() < 0.02);
            assert!(f.rmse_mm < 0.03, "{}", f.rmse_mm);
        }
    }

    #[test]
    fn super_gaussian_wins_on_deep_flat_craters_and_gaussian_on_shallow_tips() {
        let deep = lti(0.334, 0.473, 12.73);
        let pts = synth_crater(&deep, 9.31, [0.0, 0.0], 1.2, 0.035, 0.02, 5);
        let sg = fit_crater(&pts, 9.31, deep.phi_j, PMode::Fixed(12.73), "deep").unwrap();
        let g = fit_crater(&pts, 9.31, deep.phi_j, PMode::Fixed(1.0), "deep").unwrap();
        assert!(sg.rmse_mm < 0.6 * g.rmse_mm, "SG {} vs G {}", sg.rmse_mm, g.rmse_mm);
        // A shallow, low-energy cut whose profile is Gaussian-tipped (the paper's 30 % rows):
        // the fixed high P is the wrong shape there.
        let shallow = lti(0.40, 0.40, 1.5);
        let pts = synth_crater(&shallow, 3.5, [0.0, 0.0], 1.2, 0.035, 0.02, 6);
        let sg = fit_crater(&pts, 3.5, shallow.phi_j, PMode::Fixed(12.73), "shallow").unwrap();
        let g = fit_crater(&pts, 3.5, shallow.phi_j, PMode::Fixed(1.0), "shallow").unwrap();
        assert!(g.rmse_mm < sg.rmse_mm, "G {} vs SG {}", g.rmse_mm, sg.rmse_mm);
    }

    #[test]
    fn clouds_read_from_csv_and_npy_and_bad_files_are_named() {
        let d = std::env::temp_dir().join(format!("rats-cloud-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("c.csv"), "x,y,z\n# comment\n0,0,-1\n0.5,0.1,0.0\n").unwrap();
        assert_eq!(
            read_cloud(&d.join("c.csv")).unwrap(),
            vec![[0.0, 0.0, -1.0], [0.5, 0.1, 0.0]]
        );
        std::fs::write(d.join("b.csv"), "0,0,-1\n0.5,zz,0.0\n").unwrap();
        let e = read_cloud(&d.join("b.csv")).unwrap_err().to_string();
        assert!(e.contains("b.csv") && e.contains("line 2") && e.contains("zz"), "{e}");
        let a = ndarray::Array2::from_shape_vec((2, 3), vec![0.0f32, 0.0, -1.0, 1.0, 1.0, 0.0]).unwrap();
        ndarray_npy::write_npy(d.join("c.npy"), &a).unwrap();
        assert_eq!(read_cloud(&d.join("c.npy")).unwrap()[1], [1.0, 1.0, 0.0]);
        ndarray_npy::write_npy(d.join("w.npy"), &ndarray::Array2::<f64>::zeros((4, 2))).unwrap();
        let e = read_cloud(&d.join("w.npy")).unwrap_err().to_string();
        assert!(e.contains("w.npy") && e.contains("N×3"), "{e}");
        std::fs::write(d.join("e.csv"), "x,y,z\n").unwrap();
        assert!(read_cloud(&d.join("e.csv")).unwrap_err().to_string().contains("empty"));
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn bad_clouds_are_errors() {
        let l = LtiParams::default();
        let e = fit_crater(&[[0.0; 3]; 5], 6.75, l.phi_j, PMode::Free, "c.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("c.csv") && e.contains("at least 20"), "{e}");
        let mut pts = synth_crater(&l, 6.75, [0.0, 0.0], 1.0, 0.05, 0.0, 1);
        pts[7][2] = f64::NAN;
        let e = fit_crater(&pts, 6.75, l.phi_j, PMode::Free, "c.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("point 7") && e.contains("NaN"), "{e}");
        let flat: Vec<[f64; 3]> = (0..100)
            .map(|i| [i as f64 * 0.01, (i % 7) as f64 * 0.01, 0.0])
            .collect();
        let e = fit_crater(&flat, 6.75, l.phi_j, PMode::Free, "flat.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no crater"), "{e}");
        let pts = synth_crater(&l, 6.75, [0.0, 0.0], 1.0, 0.05, 0.0, 1);
        let e = fit_crater(&pts, 1.0, l.phi_j, PMode::Free, "c.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("energy_j"), "{e}");
    }
}
