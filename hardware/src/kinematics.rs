//! UR5e forward and analytical inverse kinematics from the standard DH table (SPEC §10).
//!
//! Frames: the robot's `base` and the tool flange `ee` (frame 6 of the DH chain). Lengths
//! are **metres** here, as the controller reports them; [`crate::chain`] converts to the
//! engine's millimetres at the boundary.
//!
//! DH (standard convention, `T_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)`):
//!
//! | i | d (m)  | a (m)   | α     |
//! |---|--------|---------|-------|
//! | 1 | 0.1625 | 0       | π/2   |
//! | 2 | 0      | -0.425  | 0     |
//! | 3 | 0      | -0.3922 | 0     |
//! | 4 | 0.1333 | 0       | π/2   |
//! | 5 | 0.0997 | 0       | -π/2  |
//! | 6 | 0.0996 | 0       | 0     |
//!
//! Inverse kinematics (closed form, after Hawkins' UR derivation, re-derived here):
//! with `p05 = p06 - d6·z6`, `θ1 = atan2(p05y, p05x) ± acos(d4/|p05xy|) + π/2`;
//! `θ5 = ±acos((p06x sin θ1 − p06y cos θ1 − d4)/d6)`; in frame 1 the orientation is
//! `R16 = Rz(θ2+θ3+θ4) · Ry(−θ5) · Rz(θ6)`, whose third row `(s5 c6, −s5 s6, c5)` gives θ6
//! and whose remainder gives `θ234`; the wrist centre then leaves a planar 2R problem
//! for θ2, θ3 (elbow ±). Up to 2 × 2 × 2 = 8 branches.

use glam::{DAffine3, DMat3, DVec3};

/// UR5e DH `d` (m).
pub const D: [f64; 6] = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996];
/// UR5e DH `a` (m).
pub const A: [f64; 6] = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0];
/// UR5e DH `α` (rad).
pub const ALPHA: [f64; 6] = [
    std::f64::consts::FRAC_PI_2,
    0.0,
    0.0,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

/// Below this |sin θ5| the wrist is singular (θ4 and θ6 align): IK refuses such poses.
pub const WRIST_SINGULAR: f64 = 1e-6;

fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> DAffine3 {
    DAffine3::from_rotation_z(theta)
        * DAffine3::from_translation(DVec3::new(a, 0.0, d))
        * DAffine3::from_rotation_x(alpha)
}

/// `base_from_ee` (metres) for joint angles `q` (rad).
pub fn forward(q: &[f64; 6]) -> DAffine3 {
    (0..6).fold(DAffine3::IDENTITY, |t, i| t * dh(q[i], D[i], A[i], ALPHA[i]))
}

/// Wraps an angle to (−π, π].
pub fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r -= t;
    }
    r
}

/// Every IK solution of `base_from_ee` (metres), angles wrapped to (−π, π]. Empty when the
/// pose is out of reach or at a wrist singularity; fewer than 8 on a boundary.
pub fn inverse(base_from_ee: &DAffine3) -> Vec<[f64; 6]> {
    let r = base_from_ee.matrix3;
    let p = base_from_ee.translation;
    if !(r.is_finite() && p.is_finite()) {
        return Vec::new();
    }
    let z6 = r.z_axis;
    let p05 = p - D[5] * z6;
    let rho = (p05.x * p05.x + p05.y * p05.y).sqrt();
    if rho < D[3] {
        return Vec::new();
    }
    let phi = p05.y.atan2(p05.x);
    let psi = (D[3] / rho).clamp(-1.0, 1.0).acos();
    let mut out = Vec::with_capacity(8);
    for s1 in [1.0, -1.0] {
        let t1 = phi + s1 * psi + std::f64::consts::FRAC_PI_2;
        let (sn1, c1) = t1.sin_cos();
        let c5 = (p.x * sn1 - p.y * c1 - D[3]) / D[5];
        if c5.abs() > 1.0 + 1e-12 {
            continue;
        }
        let t5a = c5.clamp(-1.0, 1.0).acos();
        // Frame 1 = base · Rz(θ1) · Tz(d1) · Rx(π/2).
        let t01 = dh(t1, D[0], A[0], ALPHA[0]);
        let t16 = t01.inverse() * *base_from_ee;
        let r16 = t16.matrix3;
        for s5 in [1.0, -1.0] {
            let t5 = s5 * t5a;
            let sn5 = t5.sin();
            if sn5.abs() < WRIST_SINGULAR {
                continue;
            }
            // Third row of R16 = (s5 c6, −s5 s6, c5). glam is column-major: row 2, col j = col(j).z.
            let t6 = (-r16.y_axis.z / sn5).atan2(r16.x_axis.z / sn5);
            // Rz(θ234) = R16 · Rz(−θ6) · Ry(θ5).
            let m = r16 * DMat3::from_rotation_z(-t6) * DMat3::from_rotation_y(t5);
            let t234 = m.x_axis.y.atan2(m.x_axis.x);
            let (s234, c234) = t234.sin_cos();
            let (d4, d5, d6) = (D[3], D[4], D[5]);
            let p14 = t16.translation
                - DVec3::new(
                    c234 * (-d6 * sn5) + s234 * d5,
                    s234 * (-d6 * sn5) - c234 * d5,
                    d6 * t5.cos(),
                );
            let _ = d4;
            let (a2, a3) = (A[1], A[2]);
            let c3 = (p14.x * p14.x + p14.y * p14.y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3);
            if c3.abs() > 1.0 + 1e-12 {
                continue;
            }
            let t3a = c3.clamp(-1.0, 1.0).acos();
            for s3 in [1.0, -1.0] {
                let t3 = s3 * t3a;
                let t2 = p14.y.atan2(p14.x) - (a3 * t3.sin()).atan2(a2 + a3 * t3.cos());
                let t4 = t234 - t2 - t3;
                out.push([wrap(t1), wrap(t2), wrap(t3), wrap(t4), wrap(t5), wrap(t6)]);
            }
        }
    }
    out
}

/// The IK solution nearest to `q_now`, each joint shifted by a multiple of 2π to lie
/// nearest its current value (UR joints turn ±2π), or `None` when out of reach.
pub fn inverse_nearest(base_from_ee: &DAffine3, q_now: &[f64; 6]) -> Option<[f64; 6]> {
    inverse(base_from_ee)
        .into_iter()
        .map(|mut q| {
            for (a, now) in q.iter_mut().zip(q_now) {
                *a = now + wrap(*a - now);
                if a.abs() > std::f64::consts::TAU {
                    *a -= std::f64::consts::TAU * a.signum();
                }
            }
            q
        })
        .min_by(|a, b| joint_distance(a, q_now).total_cmp(&joint_distance(b, q_now)))
}

/// Largest absolute joint difference (rad).
pub fn joint_distance(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// Position (m) and rotation angle (rad) between two poses.
pub fn pose_distance(a: &DAffine3, b: &DAffine3) -> (f64, f64) {
    let dp = (a.translation - b.translation).length();
    let r = a.matrix3.transpose() * b.matrix3;
    let c = ((r.x_axis.x + r.y_axis.y + r.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0);
    (dp, c.acos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_q(rng: &mut rand_chacha::ChaCha8Rng) -> [f64; 6] {
        std::array::from_fn(|_| rng.random_range(-std::f64::consts::PI..std::f64::consts::PI))
    }

    #[test]
    fn forward_at_zero_matches_the_dh_table() {
        // All joints 0: the arm lies stretched along −x: x = a2 + a3, y = −(d4 + d6)?
        // Standard UR: p = (a2 + a3, −d4 − d6, d1 − d5).
        let t = forward(&[0.0; 6]);
        let want = DVec3::new(A[1] + A[2], -(D[3] + D[5]), D[0] - D[4]);
        assert!((t.translation - want).length() < 1e-12, "{:?}", t.translation);
    }

    #[test]
    fn fk_ik_round_trip_within_1e6_m_over_thousands_of_poses() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut worst = 0.0f64;
        let mut found_original = 0;
        let n = 5000;
        for _ in 0..n {
            let q = random_q(&mut rng);
            let t = forward(&q);
            let sols = inverse(&t);
            assert!(!sols.is_empty(), "no IK for a forward pose q = {q:?}");
            for s in &sols {
                let (dp, da) = pose_distance(&forward(s), &t);
                worst = worst.max(dp);
                assert!(dp < 1e-6 && da < 1e-6, "q {q:?} -> {s:?}: {dp} m, {da} rad");
            }
            if sols.iter().any(|s| joint_distance(&s.map(wrap), &q.map(wrap)) < 1e-6) {
                found_original += 1;
            }
        }
        assert_eq!(found_original, n, "the generating joints must be one of the branches");
        eprintln!("FK∘IK over {n} random poses: worst position error {worst:.3e} m");
        assert!(worst < 1e-9, "worst {worst}");
    }

    #[test]
    fn all_eight_branches_where_they_exist() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut eight = 0;
        for _ in 0..2000 {
            let q = random_q(&mut rng);
            let t = forward(&q);
            let sols = inverse(&t);
            // Distinct branches: pairwise different by more than 1e-6 rad somewhere.
            for (i, a) in sols.iter().enumerate() {
                for b in &sols[i + 1..] {
                    assert!(joint_distance(a, b) > 1e-6, "duplicate branch {a:?}");
                }
            }
            if sols.len() == 8 {
                eight += 1;
            }
        }
        // Near the reach limits a shoulder branch loses its wrist or elbow solutions;
        // measured: 1517 of 2000 random poses have all 8.
        assert!(eight > 1400, "only {eight} of 2000 poses had 8 branches");
    }

    /// Pose error (position m, rotation vector rad) of `q` against `t`.
    fn err6(q: &[f64; 6], t: &DAffine3) -> [f64; 6] {
        let f = forward(q);
        let dp = t.translation - f.translation;
        let r = t.matrix3 * f.matrix3.transpose();
        let w = glam::DQuat::from_mat3(&r).to_scaled_axis();
        [dp.x, dp.y, dp.z, w.x, w.y, w.z]
    }

    fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> Option<[f64; 6]> {
        for c in 0..6 {
            let p = (c..6).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
            if a[p][c].abs() < 1e-12 {
                return None;
            }
            a.swap(c, p);
            b.swap(c, p);
            for r in 0..6 {
                if r != c {
                    let f = a[r][c] / a[c][c];
                    let pivot = a[c];
                    for (x, p) in a[r].iter_mut().zip(pivot) {
                        *x -= f * p;
                    }
                    b[r] -= f * b[c];
                }
            }
        }
        Some(std::array::from_fn(|i| b[i] / a[i][i]))
    }

    /// Damped Newton IK from a start: an independent way to find solutions.
    fn numeric_ik(t: &DAffine3, mut q: [f64; 6]) -> Option<[f64; 6]> {
        for _ in 0..100 {
            let e = err6(&q, t);
            if e.iter().map(|v| v * v).sum::<f64>().sqrt() < 1e-10 {
                return Some(q.map(wrap));
            }
            let h = 1e-7;
            let mut j = [[0.0; 6]; 6];
            for c in 0..6 {
                let mut qh = q;
                qh[c] += h;
                let eh = err6(&qh, t);
                for r in 0..6 {
                    j[r][c] = (e[r] - eh[r]) / h;
                }
            }
            // (JᵀJ + λ²I) dq = Jᵀe
            let mut a = [[0.0; 6]; 6];
            let mut b = [0.0; 6];
            for r in 0..6 {
                for c in 0..6 {
                    a[r][c] = (0..6).map(|k| j[k][r] * j[k][c]).sum::<f64>() + if r == c { 1e-9 } else { 0.0 };
                }
                b[r] = (0..6).map(|k| j[k][r] * e[k]).sum();
            }
            let dq = solve6(a, b)?;
            for k in 0..6 {
                q[k] += dq[k].clamp(-0.5, 0.5);
            }
        }
        None
    }

    #[test]
    fn no_numerically_found_solution_is_missing_from_the_analytical_set() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut checked = 0;
        for _ in 0..40 {
            let t = forward(&random_q(&mut rng));
            let sols = inverse(&t);
            for _ in 0..40 {
                if let Some(q) = numeric_ik(&t, random_q(&mut rng)) {
                    checked += 1;
                    let near = sols
                        .iter()
                        .map(|s| {
                            joint_distance(&s.map(wrap), &q).min(
                                // angles near ±π may wrap differently
                                s.iter().zip(&q).map(|(a, b)| wrap(a - b).abs()).fold(0.0, f64::max),
                            )
                        })
                        .fold(f64::INFINITY, f64::min);
                    assert!(
                        near < 1e-5,
                        "numeric solution {q:?} not among the {} analytical ones",
                        sols.len()
                    );
                }
            }
        }
        assert!(checked > 400, "only {checked} numeric solves converged");
    }

    #[test]
    fn out_of_reach_and_non_finite_poses_have_no_solution() {
        let far = DAffine3::from_translation(DVec3::new(2.0, 0.0, 0.3));
        assert!(inverse(&far).is_empty());
        let nan = DAffine3::from_translation(DVec3::new(f64::NAN, 0.0, 0.3));
        assert!(inverse(&nan).is_empty());
    }

    #[test]
    fn nearest_branch_is_the_current_one() {
        let q = [0.3, -1.2, 1.4, -1.7, -1.57, 0.2];
        let t = forward(&q);
        let s = inverse_nearest(&t, &q).unwrap();
        assert!(joint_distance(&s, &q) < 1e-9, "{s:?}");
    }
}
