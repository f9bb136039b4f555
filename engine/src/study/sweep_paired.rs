//! Paired comparisons of a sweep's modes: feedback − feedforward per design point, paired
//! by seed. The plant keys its draws by shot and scan index (common random numbers,
//! `plant::draws`), so the two runs of one seed face the same rig and the same noise; the
//! per-seed differences then have far less spread than either mode, and their mean's 95 %
//! confidence interval is the Student-t interval `mean ± t(0.975, n − 1) sd / √n` over the
//! `n` seeds run in both modes.

use serde_json::Value;
use std::collections::BTreeMap;

/// The metrics compared, in column order.
pub const PAIRED_METRICS: [&str; 7] = [
    "iou",
    "overcut_pct",
    "undercut_pct",
    "rmse_mm",
    "shots",
    "collateral_mm3",
    "max_overcut_mm",
];

/// The 0.975 quantile of Student's t with `df` degrees of freedom (`df ≥ 1`): the table to
/// 30, then the Cornish–Fisher expansion about the normal quantile (within 1e-4 there).
pub fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    if (1..=30).contains(&df) {
        return TABLE[df - 1];
    }
    let z: f64 = 1.959_963_985;
    let v = df.max(1) as f64;
    z + (z.powi(3) + z) / (4.0 * v)
        + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * v * v)
        + (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z) / (384.0 * v.powi(3))
}

/// Mean, and the 95 % t-interval's bounds, of `d` (NaN bounds for fewer than 2 values).
pub fn mean_ci(d: &[f64]) -> (f64, f64, f64) {
    let n = d.len();
    if n == 0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let mean = d.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, f64::NAN, f64::NAN);
    }
    let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0)).sqrt();
    let h = t_975(n - 1) * sd / (n as f64).sqrt();
    (mean, mean - h, mean + h)
}

/// Per design point (the values of `label_cols` other than `mode`), the seeds run in both
/// modes and, per metric, the mean of feedback − feedforward and its 95 % interval:
/// columns `pairs, <m>_diff_mean, <m>_diff_ci_lo, <m>_diff_ci_hi` beside the labels.
/// Design points with no seed run in both modes are left out.
pub fn paired_differences(rows: &[Value], label_cols: &[String]) -> Vec<BTreeMap<String, String>> {
    let labels: Vec<&String> = label_cols.iter().filter(|c| c.as_str() != "mode").collect();
    // A swept field's value as text: strings as themselves (a TOML string field arrives as
    // the JSON string `"\"none\""`; its JSON form would keep the escapes), the rest as JSON.
    let text = |v: &Value| match v {
        Value::String(s) => s.trim_matches('"').to_string(),
        v => v.to_string(),
    };
    let key = |r: &Value| -> Vec<String> { labels.iter().map(|c| text(&r[c.as_str()])).collect() };
    // design point → seed → (feedforward, feedback)
    type Pair<'a> = (Option<&'a Value>, Option<&'a Value>);
    let mut groups: BTreeMap<Vec<String>, BTreeMap<u64, Pair>> = BTreeMap::new();
    for r in rows {
        let Some(seed) = r["seed"].as_u64() else { continue };
        let slot = groups.entry(key(r)).or_default().entry(seed).or_default();
        match r["mode"].as_str() {
            Some("feedforward") => slot.0 = Some(r),
            Some("feedback") => slot.1 = Some(r),
            _ => {}
        }
    }
    let mut out = Vec::new();
    for (k, seeds) in groups {
        let pairs: Vec<(&Value, &Value)> = seeds.values().filter_map(|(a, b)| Some(((*a)?, (*b)?))).collect();
        if pairs.is_empty() {
            continue;
        }
        let mut row = BTreeMap::new();
        for (c, v) in labels.iter().zip(&k) {
            row.insert((*c).clone(), v.replace(',', ";"));
        }
        row.insert("pairs".to_string(), pairs.len().to_string());
        for m in PAIRED_METRICS {
            let d: Vec<f64> = pairs
                .iter()
                .filter_map(|(ff, fb)| Some(fb[m].as_f64()? - ff[m].as_f64()?))
                .collect();
            let (mean, lo, hi) = mean_ci(&d);
            row.insert(format!("{m}_diff_mean"), format!("{mean:.6}"));
            row.insert(format!("{m}_diff_ci_lo"), format!("{lo:.6}"));
            row.insert(format!("{m}_diff_ci_hi"), format!("{hi:.6}"));
        }
        out.push(row);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_string_field_is_written_without_quotes_or_escapes() {
        let row = |mode: &str, seed: u64, iou: f64| serde_json::json!({"mode": mode, "seed": seed, "iou": iou, "plant.bias": "\"none\"", "scenario": "s"});
        let rows = vec![
            row("feedforward", 1, 0.5),
            row("feedback", 1, 0.6),
            row("feedforward", 2, 0.5),
            row("feedback", 2, 0.7),
        ];
        let cols: Vec<String> = ["mode", "plant.bias", "scenario"].map(String::from).to_vec();
        let p = paired_differences(&rows, &cols);
        assert_eq!(p.len(), 1);
        assert_eq!(p[0]["plant.bias"], "none");
        assert_eq!(p[0]["scenario"], "s");
    }

    #[test]
    fn t_quantiles_match_the_table_and_approach_the_normal() {
        assert_eq!(t_975(1), 12.706);
        assert_eq!(t_975(9), 2.262);
        assert!((t_975(31) - 2.0395).abs() < 2e-4, "{}", t_975(31));
        assert!((t_975(60) - 2.0003).abs() < 2e-4, "{}", t_975(60));
        assert!((t_975(100_000) - 1.96).abs() < 1e-3);
        assert!((30..200).all(|d| t_975(d + 1) < t_975(d)), "decreasing");
    }

    #[test]
    fn paired_differences_pair_by_seed_and_give_a_t_interval() {
        let row = |mode: &str, seed: u64, iou: f64, nodes: &str| serde_json::json!({"mode": mode, "seed": seed, "iou": iou, "planner.nodes": nodes, "scenario": "s", "shots": 10});
        // Design point 500: differences 0.1, 0.2, 0.3 (mean 0.2, sd 0.1, t(2) = 4.303).
        // Seed 4 has only feedforward and is left out; design point 800 has no pair.
        let rows = vec![
            row("feedforward", 1, 0.5, "500"),
            row("feedback", 1, 0.6, "500"),
            row("feedback", 2, 0.9, "500"),
            row("feedforward", 2, 0.7, "500"),
            row("feedforward", 3, 0.1, "500"),
            row("feedback", 3, 0.4, "500"),
            row("feedforward", 4, 0.1, "500"),
            row("feedforward", 1, 0.1, "800"),
        ];
        let cols: Vec<String> = ["mode", "planner.nodes", "scenario"].map(String::from).to_vec();
        let p = paired_differences(&rows, &cols);
        assert_eq!(p.len(), 1);
        let r = &p[0];
        assert_eq!((r["pairs"].as_str(), r["planner.nodes"].as_str()), ("3", "500"));
        let v = |k: &str| r[k].parse::<f64>().unwrap();
        let h = 4.303 * 0.1 / 3f64.sqrt();
        assert!((v("iou_diff_mean") - 0.2).abs() < 1e-6);
        assert!((v("iou_diff_ci_lo") - (0.2 - h)).abs() < 1e-6);
        assert!((v("iou_diff_ci_hi") - (0.2 + h)).abs() < 1e-6);
        assert_eq!(v("shots_diff_mean"), 0.0);
        assert!(r["overcut_pct_diff_mean"].contains("NaN") || r["overcut_pct_diff_mean"].contains("nan"));
    }
}
