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
    let labels: Vec<&str> = series.iter().map(|s| s.0).filter(|n| !n.is_empty()).collect();
    let legend = (series.len() > 1).then(|| legend_position(&c, &points, &labels, symbols).0);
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
    if let Some(pos) = legend {
        c.configure_series_labels()
            .position(pos)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(e)?;
    }
    Ok(())
}

/// Where the legend of `labels` covers the least of the data: of the
/// plotting area's corners and edges, the box plotters would draw (its
/// text's estimated size, a 30-pixel key, 10-pixel margins, 5 pixels from
/// the area's edge) over the fewest points of the lines, sampled 16 times
/// per segment, and of the first `symbols` series' symbols; ties in the
/// order below (upper right first). A legend over the densest part of a
/// curve hides what the figure is about. Also the number of sampled points
/// the chosen box covers.
pub(crate) fn legend_position<DB: DrawingBackend>(
    c: &ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    points: &[Vec<(f64, f64)>],
    labels: &[&str],
    symbols: usize,
) -> (SeriesLabelPosition, usize) {
    use SeriesLabelPosition::*;
    let order = [
        UpperRight,
        UpperLeft,
        LowerRight,
        LowerLeft,
        MiddleRight,
        MiddleLeft,
        UpperMiddle,
        LowerMiddle,
    ];
    let font: TextStyle = ("sans-serif", 14).into_font().into();
    let mut text = MultiLineText::<_, &str>::new((0, 0), &font);
    for l in labels {
        text.push_line(*l);
    }
    let Ok((tw, th)) = text.estimate_dimension() else {
        return (UpperRight, usize::MAX);
    };
    let (w, h) = (tw + 30 + 20, th + 20);
    let area = c.plotting_area();
    let (aw, ah) = area.dim_in_pixel();
    let (aw, ah) = (aw as i32, ah as i32);
    let base = area.get_base_pixel();
    // The data in the plotting area's pixels.
    let mut px: Vec<(i32, i32)> = Vec::new();
    for (k, line) in points.iter().enumerate() {
        let at = |p: &(f64, f64)| {
            let b = c.backend_coord(p);
            (f64::from(b.0 - base.0), f64::from(b.1 - base.1))
        };
        if k < symbols || line.len() == 1 {
            px.extend(line.iter().map(&at).map(|(x, y)| (x as i32, y as i32)));
            continue;
        }
        for seg in line.windows(2) {
            let (a, b) = (at(&seg[0]), at(&seg[1]));
            for t in 0..16 {
                let f = t as f64 / 16.0;
                px.push(((a.0 + f * (b.0 - a.0)) as i32, (a.1 + f * (b.1 - a.1)) as i32));
            }
        }
        if let Some(p) = line.last() {
            let (x, y) = at(p);
            px.push((x as i32, y as i32));
        }
    }
    let corner = |pos: &SeriesLabelPosition| -> (i32, i32) {
        let x = match pos {
            UpperLeft | MiddleLeft | LowerLeft => 5,
            UpperRight | MiddleRight | LowerRight => aw - w - 5,
            _ => (aw - w) / 2,
        };
        let y = match pos {
            UpperLeft | UpperMiddle | UpperRight => 5,
            LowerLeft | LowerMiddle | LowerRight => ah - h - 5,
            _ => (ah - h) / 2,
        };
        (x, y)
    };
    let covered = |pos: &SeriesLabelPosition| {
        let (x0, y0) = corner(pos);
        px.iter()
            .filter(|&&(x, y)| x >= x0 && x <= x0 + w && y >= y0 && y <= y0 + h)
            .count()
    };
    let mut best = (UpperRight, usize::MAX);
    for pos in order {
        let n = covered(&pos);
        if n < best.1 {
            best = (pos, n);
        }
    }
    best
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The legend goes where the lines are not: a rising diagonal leaves
    /// the upper left free, a line along the top the lower right (the
    /// first free place in the order of preference), and the box chosen
    /// covers none of the sampled points.
    #[test]
    fn the_legend_is_placed_clear_of_the_lines() {
        crate::report::load_font().unwrap();
        let mut buf = vec![0u8; 600 * 400 * 3];
        let root = BitMapBackend::with_buffer(&mut buf, (600, 400)).into_drawing_area();
        let chart = ChartBuilder::on(&root)
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..1.0, 0.0..1.0)
            .unwrap();
        let line = |f: &dyn Fn(f64) -> f64| (0..=20).map(|i| i as f64 / 20.0).map(|x| (x, f(x))).collect::<Vec<_>>();
        let labels = ["first series", "second series"];
        let rising = [line(&|x| x), line(&|x| 0.9 * x + 0.05)];
        assert_eq!(
            legend_position(&chart, &rising, &labels, 0),
            (SeriesLabelPosition::UpperLeft, 0)
        );
        let top = [line(&|_| 0.95), line(&|_| 0.9)];
        assert_eq!(
            legend_position(&chart, &top, &labels, 0),
            (SeriesLabelPosition::LowerRight, 0)
        );
    }
}
