//! `rats fit CRATERS`: LTI parameter regression (SPEC §9) printed as the paper's Table II.
//!
//! CRATERS is one crater or a folder of them:
//! - a point cloud: `.csv` rows `x,y,z` (mm, optional header, `#` comments) or an N×3
//!   `.npy` (f32/f64), the crater's surface points in any frame with z up;
//! - an OCT volume (a folder of `.tif`/`.jpg` B-scans, or a 3-D `.npy`), whose extracted
//!   surface is the cloud;
//! - a folder of `.csv`/`.npy` clouds (one crater each, in natural order).
//!
//! Each crater's shot energy comes from `--energy-j`, `--duty`, or its file name
//! (`pwm50`, `duty50`, `50pct`: the Table I mean energy at that duty cycle).

use anyhow::{bail, Context, Result};
use clap::Args;
use rats_engine::model::heightfield::Grid;
use rats_engine::model::lti::{self, LtiParams};
use rats_engine::see::fit::{self, TableRow};
use rats_engine::see::geometry::OctSpacing;
use rats_engine::see::oct::{self, ExtractParams, LoadOptions, Volume};
use serde_json::json;
use std::path::{Path, PathBuf};

/// `rats fit` arguments.
#[derive(Args)]
pub struct FitArgs {
    /// A crater point cloud (.csv / .npy N×3), an OCT volume (B-scan folder or 3-D .npy),
    /// or a folder of point clouds.
    pub craters: PathBuf,
    /// Hold P at this value in the fixed-P fit (default: the mean of the free fits).
    #[arg(long = "p")]
    pub p_fixed: Option<f64>,
    /// Shot energy of every crater (J).
    #[arg(long, conflicts_with = "duty")]
    pub energy_j: Option<f64>,
    /// Duty cycle of every crater (%): Table I mean energy.
    #[arg(long)]
    pub duty: Option<f64>,
    /// Ablation threshold φ (J).
    #[arg(long, default_value_t = LtiParams::default().phi_j)]
    pub phi_j: f64,
    /// OCT voxel spacing `x,y,z` (mm) for volume input (default: sidecar or SPEC §7).
    #[arg(long, value_delimiter = ',')]
    pub spacing_mm: Option<Vec<f64>>,
    /// Print JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Instead of reading CRATERS, write synthetic craters there first (`pwm{30,50,70,90}_{1,2,3}.csv`
    /// from the true `A,σ,P` of `--truth`, 0.02 mm noise, OCT lateral pitch) and report how
    /// well the fit recovers them.
    #[arg(long)]
    pub synthesize: bool,
    /// True `A,sigma,P` of synthesized craters.
    #[arg(long, value_delimiter = ',', default_values_t = [0.334, 0.473, 12.73])]
    pub truth: Vec<f64>,
    /// Noise sd of synthesized craters (mm).
    #[arg(long, default_value_t = 0.02)]
    pub noise_mm: f64,
    /// Seed of synthesized craters.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn synthesize(a: &FitArgs) -> Result<()> {
    let lti = LtiParams {
        a_mm_per_j: a.truth[0],
        sigma_mm: a.truth[1],
        p: a.truth[2],
        phi_j: a.phi_j,
        ..LtiParams::default()
    };
    std::fs::create_dir_all(&a.craters).with_context(|| format!("cannot create {}", a.craters.display()))?;
    let mut k = 0u64;
    for duty in [30.0, 50.0, 70.0, 90.0] {
        for trial in 1..=3 {
            k += 1;
            let e = lti::energy_from_duty(duty)?;
            let seed = rats_engine::rng::derive_seed(a.seed, "synth-crater", k);
            // OCT pitch: 14 µm along A-scans, 28 µm across B-scans (here both 0.02 mm).
            let pts = fit::synth_crater(&lti, e, [0.0, 0.0], 1.2, 0.02, a.noise_mm, seed);
            let mut text = String::from("x,y,z\n");
            for p in pts {
                text.push_str(&format!("{:.5},{:.5},{:.5}\n", p[0], p[1], p[2]));
            }
            std::fs::write(a.craters.join(format!("pwm{duty:.0}_{trial}.csv")), text)?;
        }
    }
    Ok(())
}

fn duty_from_name(name: &str) -> Option<f64> {
    let n = name.to_ascii_lowercase();
    for key in ["pwm", "duty"] {
        if let Some(i) = n.find(key) {
            let digits: String = n[i + key.len()..]
                .trim_start_matches(['_', '-', '='])
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.')
                .collect();
            if let Ok(v) = digits.parse() {
                return Some(v);
            }
        }
    }
    let i = n.find("pct")?;
    let digits: String = n[..i]
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

fn is_volume_dir(p: &Path) -> bool {
    p.is_dir() && oct::volume::bscan_files(p).map(|f| !f.is_empty()).unwrap_or(false)
}

fn cloud_of(path: &Path, a: &FitArgs) -> Result<Vec<[f64; 3]>> {
    let is_3d_npy = path.extension().is_some_and(|e| e == "npy") && ndarray_npy_dims(path).is_some_and(|d| d == 3);
    if is_volume_dir(path) || is_3d_npy {
        let opts = LoadOptions {
            spacing: a.spacing_mm.as_ref().map(|s| OctSpacing {
                x_mm: s[0],
                y_mm: s[1],
                z_mm: s[2],
            }),
            origin_mm: None,
        };
        let vol = Volume::load_with(path, &opts)?;
        let [x0, y0, x1, y1] = vol.bounds_mm();
        let g = Grid {
            nx: 2,
            ny: 2,
            spacing_mm: (x1 - x0).max(y1 - y0).max(1e-3),
            origin_mm: [x0, y0],
        };
        let ex = oct::extract_surface_with(&vol, &g, &ExtractParams::default(), &path.display().to_string())?;
        return Ok((0..vol.nx * vol.ny)
            .map(|i| [vol.x_mm(i % vol.nx), vol.y_mm(i / vol.nx), ex.ascan_z_mm[i] as f64])
            .collect());
    }
    Ok(fit::read_cloud(path)?)
}

/// Number of dimensions in a `.npy` header, if readable (only the header is read).
fn ndarray_npy_dims(path: &Path) -> Option<usize> {
    rats_engine::input::npy::read_header(path).ok().map(|h| h.shape.len())
}

/// Runs `rats fit`.
pub fn run(a: FitArgs) -> Result<()> {
    if a.truth.len() != 3 {
        bail!("--truth {:?}: give A,sigma,P (three numbers)", a.truth);
    }
    if let Some(s) = &a.spacing_mm {
        if s.len() != 3 {
            bail!("--spacing-mm {s:?}: give x,y,z (three numbers, mm)");
        }
    }
    if a.synthesize {
        synthesize(&a)?;
    }
    let files: Vec<PathBuf> = if a.craters.is_dir() && !is_volume_dir(&a.craters) {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&a.craters)
            .with_context(|| format!("cannot list {}", a.craters.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "csv" || e == "npy") || is_volume_dir(p))
            .collect();
        v.sort_by_key(|p| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        });
        if v.is_empty() {
            bail!(
                "{}: no crater files (.csv, .npy) or B-scan folders in it",
                a.craters.display()
            );
        }
        v
    } else {
        vec![a.craters.clone()]
    };
    let mut craters = Vec::new();
    for f in &files {
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let energy = match (a.energy_j, a.duty) {
            (Some(e), _) => e,
            (None, Some(d)) => lti::energy_from_duty(d)?,
            (None, None) => match duty_from_name(&name) {
                Some(d) => lti::energy_from_duty(d).with_context(|| format!("{}: duty {d} % from the file name", f.display()))?,
                None => bail!(
                    "{}: no shot energy: give --energy-j or --duty, or name the file with its duty cycle (e.g. pwm50_1.csv)",
                    f.display()
                ),
            },
        };
        let pts = cloud_of(f, &a)?;
        craters.push((f.display().to_string(), energy, pts));
    }
    let (rows, p_fix) = fit::fit_table(&craters, a.phi_j, a.p_fixed)?;
    if a.synthesize {
        let rel = |f: &dyn Fn(&TableRow) -> f64, t: f64| {
            rows.iter().map(|r| (f(r) / t - 1.0).abs()).fold(0.0, f64::max) * 100.0
        };
        eprintln!(
            "recovery over {} synthetic craters (truth A {}, σ {}, P {}; noise {} mm), largest error: A {:.2} %, σ {:.2} %, P {:.2} % (P free fit)",
            rows.len(),
            a.truth[0],
            a.truth[1],
            a.truth[2],
            a.noise_mm,
            rel(&|r| r.free.a_mm_per_j, a.truth[0]),
            rel(&|r| r.free.sigma_mm, a.truth[1]),
            rel(&|r| r.free.p, a.truth[2]),
        );
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({ "p_fixed": p_fix, "phi_j": a.phi_j, "craters": rows }))?
        );
        return Ok(());
    }
    print_table(&rows, p_fix);
    Ok(())
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let sd = if v.len() > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (m, sd)
}

fn print_table(rows: &[TableRow], p_fix: f64) {
    println!("Fitting results, Gaussian vs super-Gaussian (SG); A, σ and RMSE (SG) with P fixed at {p_fix:.2}");
    println!(
        "{:>6} {:>5} {:>8} {:>8} {:>8} {:>10} {:>10}  crater",
        "PWM %", "trial", "P (SG)", "A", "σ (mm)", "RMSE (SG)", "RMSE (G)"
    );
    let mut trial: std::collections::HashMap<String, usize> = Default::default();
    for r in rows {
        let duty = lti::duty_from_energy(r.energy_j)
            .map(|d| format!("{d:.0}"))
            .unwrap_or("-".into());
        let t = trial.entry(duty.clone()).or_insert(0);
        *t += 1;
        let (sg, g) = (r.fixed.rmse_mm, r.gaussian.rmse_mm);
        let mark = |a: f64, b: f64| if a <= b { "*" } else { " " };
        println!(
            "{:>6} {:>5} {:>8.2} {:>8.3} {:>8.3} {:>9.3}{} {:>9.3}{}  {}",
            duty,
            t,
            r.free.p,
            r.fixed.a_mm_per_j,
            r.fixed.sigma_mm,
            sg,
            mark(sg, g),
            g,
            mark(g, sg),
            r.source
        );
    }
    let col = |f: &dyn Fn(&TableRow) -> f64| mean_sd(&rows.iter().map(f).collect::<Vec<_>>());
    let cols = [
        col(&|r| r.free.p),
        col(&|r| r.fixed.a_mm_per_j),
        col(&|r| r.fixed.sigma_mm),
        col(&|r| r.fixed.rmse_mm),
        col(&|r| r.gaussian.rmse_mm),
    ];
    println!(
        "{:>12} {:>8.2} {:>8.3} {:>8.3} {:>10.3} {:>10.3}",
        "average", cols[0].0, cols[1].0, cols[2].0, cols[3].0, cols[4].0
    );
    println!(
        "{:>12} {:>8.2} {:>8.3} {:>8.3} {:>10.3} {:>10.3}",
        "std. dev.", cols[0].1, cols[1].1, cols[2].1, cols[3].1, cols[4].1
    );
    println!("(* marks the lower RMSE of the two models)");
}
