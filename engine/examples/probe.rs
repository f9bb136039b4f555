use rats_engine::kernels::*;
use rats_engine::scenario::Scenario;
fn main() {
    let sc = Scenario::builtin("square_well").unwrap().unwrap();
    let scene = sc.build_scene(1).unwrap();
    let lti = sc.laser().lti;
    let g = GridInfo::from(scene.grid());
    let m = Model::from(&lti);
    let z = scene.z0.z_mm.clone();
    let mut visited = 0u64; let mut inside = 0u64; let mut flat = 0u64;
    let n = 2000;
    for k in 0..n {
        let e = 2.0 + 3.0 * (k as f32 / n as f32);
        let s = KShot::new(&lti, [0.1 * (k % 7) as f32, 0.05, 0.0], [0.1, -0.12], e);
        let fp = Footprint::new(&g, &s, -1.5, 0.0).unwrap();
        for iy in fp.iy0..=fp.iy1 {
            let y = g.origin_y_mm + iy as f32 * g.spacing_mm;
            if let Some((a, b)) = fp.row(&g, y) { for ix in a..=b {
                visited += 1;
                let x = g.origin_x_mm + ix as f32 * g.spacing_mm;
                let (wx, wy, wz) = (x - s.aim[0], y - s.aim[1], z[0] - s.aim[2]);
                let along = wx * s.dir[0] + wy * s.dir[1] + wz * s.dir[2];
                let r2 = wx*wx+wy*wy+wz*wz-along*along;
                if r2 < s.r_max2 { inside += 1; if r2 * m.inv_two_sigma2 < m.q_flat { flat += 1; } }
            }}
        }
    }
    println!("per shot: visited {} inside {} flat {}", visited / n, inside / n, flat / n);
    let t = std::time::Instant::now();
    let mut acc = 0.0;
    for k in 0..20000 {
        let s = KShot::new(&lti, [0.1 * (k % 7) as f32, 0.05, 0.0], [0.1, -0.12], 3.0 + (k % 5) as f32 * 0.1);
        acc += evaluate_shot(&g, &m, &z, &scene.target, &scene.constraint, &scene.roi, &s, -1.5, 0.0, 2.0).delta_sum_sq;
    }
    println!("evaluate_shot: {:.2} us each ({acc:.1})", t.elapsed().as_secs_f64() / 20000.0 * 1e6);
}
