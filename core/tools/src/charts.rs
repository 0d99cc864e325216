//! Line charts of the report and of `compare`: lines, or symbols for data
//! from particles, a logarithmic axis drawn as log10 on a linear one.

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

/// One line chart in `area`.
pub(crate) fn line_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    series: &[(&str, &[f64], &[f64], RGBColor)],
    log_y: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    marked_chart(area, title, xlabel, series, 0, log_y)
}

/// [`line_chart`] with the first `symbols` series drawn as symbols (data
/// from particles) and the rest as lines (fields, references).
pub(crate) fn marked_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    series: &[(&str, &[f64], &[f64], RGBColor)],
    symbols: usize,
    log_y: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    // A logarithmic axis is drawn as log10(y) on a linear one, labelled 10^v;
    // its lower end comes from the first series (the data), not from the
    // references' tails.
    let lo = if log_y {
        series[0]
            .2
            .iter()
            .copied()
            .filter(|y| *y > 0.0)
            .fold(f64::INFINITY, f64::min)
            .max(1e-12)
            * 0.3
    } else {
        f64::NEG_INFINITY
    };
    let map = |y: f64| if log_y { y.log10() } else { y };
    let points: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|(_, x, y, _)| {
            x.iter()
                .zip(y.iter())
                .filter(|p| p.1.is_finite() && *p.1 >= lo && (!log_y || *p.1 > 0.0))
                .map(|(a, b)| (*a, map(*b)))
                .collect()
        })
        .collect();
    let xs: Vec<f64> = points.iter().flatten().map(|p| p.0).collect();
    let ys: Vec<f64> = points.iter().flatten().map(|p| p.1).collect();
    let ((x0, x1), (y0, y1)) = (range(&xs), range(&ys));
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e}");
    let mut c = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(e)?;
    let fmt = |v: &f64| {
        if log_y {
            format!("{:.0e}", 10f64.powf(*v))
        } else if v.abs() <= 1e-9 * (y1 - y0).abs() {
            // Zero, up to the round-off of the tick positions (3.5e-18 drawn otherwise).
            "0".into()
        } else if v.abs() < 1e-2 || v.abs() >= 1e4 {
            format!("{v:.1e}")
        } else {
            // Three significant digits, trailing zeros dropped.
            let s = format!("{v:.3}");
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        }
    };
    c.configure_mesh()
        .x_desc(xlabel)
        .y_label_formatter(&fmt)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(e)?;
    for (k, ((name, _, _, col), pts)) in series.iter().zip(points).enumerate() {
        if k < symbols {
            c.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, col.filled())))
                .map_err(e)?
                .label(*name)
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, col.filled()));
        } else if name.is_empty() {
            // A second line of the series before it (no legend entry).
            c.draw_series(LineSeries::new(pts, col.stroke_width(2))).map_err(e)?;
        } else {
            c.draw_series(LineSeries::new(pts, col.stroke_width(2)))
                .map_err(e)?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2)));
        }
    }
    if series.len() > 1 {
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(e)?;
    }
    Ok(())
}

/// The finite values' span, padded by 5% (or around a single value).
pub(crate) fn range(v: &[f64]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &x in v.iter().filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-300 {
        let pad = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        return (lo - pad, hi + pad);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}
