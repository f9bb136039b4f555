//! `summary.png` of a sweep (`rats sweep summarize`), from its [`crate::study::sweep_plot::PlotSpec`].

use super::{register_font, ReportError};
use plotters::prelude::*;
use std::path::Path;

/// Colours of the series (modes) of a sweep plot, in order.
const SERIES_COLORS: [RGBColor; 6] = [
    RGBColor(30, 90, 180),
    RGBColor(220, 90, 30),
    RGBColor(40, 150, 70),
    RGBColor(150, 60, 160),
    RGBColor(120, 120, 120),
    RGBColor(200, 40, 60),
];

/// Draws `summary.png` for a sweep from its [`crate::study::sweep_plot::PlotSpec`]: one row of
/// panels per metric, one column per facet value, each mode a labelled series of means
/// with ± 1 sd error bars against the swept field.
pub fn draw_sweep_summary(spec: &crate::study::sweep_plot::PlotSpec, png: &Path) -> Result<(), ReportError> {
    register_font()?;
    let fail = |e: &dyn std::fmt::Display| ReportError::Draw {
        path: png.to_path_buf(),
        message: e.to_string(),
    };
    let cols = spec.columns.max(1);
    let rows = spec.panels.len().div_ceil(cols).max(1);
    let (w, h) = ((520 * cols).max(1100) as u32, (320 * rows + 90) as u32);
    let root = BitMapBackend::new(png, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (head, body) = root.split_vertically(80);
    head.draw(&Text::new(spec.title.clone(), (15, 10), ("sans-serif", 22)))
        .map_err(|e| fail(&e))?;
    head.draw(&Text::new(
        format!("{}; error bars: {}", spec.legend_title, spec.error_bars),
        (15, 45),
        ("sans-serif", 17),
    ))
    .map_err(|e| fail(&e))?;
    let areas = body.split_evenly((rows, cols));
    // Every panel shares the x range; each metric row shares its y range.
    let xs: Vec<f64> = spec
        .panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.x)))
        .collect();
    let (x_lo, x_hi) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (x_lo, x_hi) = if !x_lo.is_finite() {
        (-0.5, 0.5)
    } else if spec.x_categories.is_some() || x_hi <= x_lo {
        (x_lo - 0.5, x_hi + 0.5)
    } else {
        let pad = 0.06 * (x_hi - x_lo);
        (x_lo - pad, x_hi + pad)
    };
    for (k, (area, panel)) in areas.iter().zip(&spec.panels).enumerate() {
        let same_metric = spec.panels.iter().filter(|p| p.metric == panel.metric);
        let y_hi = same_metric
            .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.mean + q.sd)))
            .filter(|v| v.is_finite())
            .fold(1.0, f64::max)
            * 1.12;
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 17))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(x_lo..x_hi, 0.0..y_hi)
            .map_err(|e| fail(&e))?;
        let cats = spec.x_categories.clone();
        let x_fmt = move |x: &f64| match &cats {
            Some(c) if (x - x.round()).abs() < 1e-9 && *x >= 0.0 => c.get(*x as usize).cloned().unwrap_or_default(),
            Some(_) => String::new(),
            None => format!("{x}"),
        };
        chart
            .configure_mesh()
            .x_desc(spec.x_title.as_str())
            .y_desc(panel.y_title.as_str())
            .x_label_formatter(&x_fmt)
            .draw()
            .map_err(|e| fail(&e))?;
        let cap = 0.012 * (x_hi - x_lo);
        for (i, series) in panel.series.iter().enumerate() {
            let c = SERIES_COLORS[i % SERIES_COLORS.len()];
            let pts: Vec<(f64, f64)> = series.points.iter().map(|p| (p.x, p.mean)).collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                .map_err(|e| fail(&e))?
                .label(series.label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            chart
                .draw_series(series.points.iter().flat_map(|p| {
                    let (lo, hi) = (p.mean - p.sd, p.mean + p.sd);
                    [
                        PathElement::new(vec![(p.x, lo), (p.x, hi)], c.stroke_width(2)),
                        PathElement::new(vec![(p.x - cap, lo), (p.x + cap, lo)], c.stroke_width(2)),
                        PathElement::new(vec![(p.x - cap, hi), (p.x + cap, hi)], c.stroke_width(2)),
                    ]
                }))
                .map_err(|e| fail(&e))?;
            chart
                .draw_series(pts.iter().map(|&(x, y)| Circle::new((x, y), 4, c.filled())))
                .map_err(|e| fail(&e))?;
        }
        // The legend in the first panel of each row names the modes.
        if k % cols == 0 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| fail(&e))?;
        }
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}
