//! `mesoflow report RUN_DIR`: figures of a run as PNG files and a page
//! linking them, in `RUN_DIR/report/`.
//!
//! * `monitors.png` — the monitor time series that tell stationarity:
//!   Var[αp] (relative to t = 0), the fluid kinetic energy, the mean
//!   particle velocity along gravity, the mean pressure gradient;
//! * `fig1_slice.png` — the analogue of the paper's Fig. 1: αp/⟨αp⟩ and
//!   the fluid velocity along gravity on the mid plane of the last field
//!   snapshot, with the cells at αp ≥ 3⟨αp⟩ outlined;
//! * `fig2a_slip.png`, `fig2b_pdf.png` — the analogues of Fig. 2 from the
//!   `cit` statistics (`stats/cit_slip.csv`, `stats/cit_alpha_pdf.csv`);
//! * `fig3_two_point.png` — the analogue of Fig. 3: the r.d.f. (Lagrangian
//!   and Eulerian) and the velocity correlation, streamwise and spanwise;
//! * `fig4_theta.png` — the analogue of Fig. 4: Θ conditioned on αp, all
//!   blocks and by the sign of ∇·ũp (`stats/cit_theta.csv`);
//! * `findings.md` — the paper's findings measured on the run (module
//!   `findings`), also tabled on the page;
//! * `index.html` — the figures with the run's case and summary.
//!
//! Text is drawn with DejaVu Sans (Debian package `fonts-dejavu-core`,
//! installed by `scripts/ensure-deps`). Each file is written under a
//! temporary name and renamed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;

use mesoflow::output::write_atomic;

mod findings;
mod verdicts;
use verdicts::adaptive_split;

pub(crate) use crate::charts::{line_chart, marked_chart, range};

const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// A CSV table: header and rows of numbers (non-numbers as NaN).
pub(crate) struct Table {
    pub(crate) columns: Vec<String>,
    pub(crate) rows: Vec<Vec<f64>>,
}

impl Table {
    pub(crate) fn read(path: &Path) -> Result<Table> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut lines = text.lines();
        let columns: Vec<String> = lines
            .next()
            .ok_or_else(|| anyhow!("{}: empty file", path.display()))?
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        let rows = lines
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').map(|v| v.trim().parse().unwrap_or(f64::NAN)).collect())
            .collect();
        Ok(Table { columns, rows })
    }

    /// The first row's value of column `name` (NaN if absent).
    pub(crate) fn first(&self, name: &str) -> f64 {
        let k = self.columns.iter().position(|c| c == name);
        k.and_then(|k| self.rows.first().and_then(|r| r.get(k).copied()))
            .unwrap_or(f64::NAN)
    }

    pub(crate) fn col(&self, name: &str) -> Option<Vec<f64>> {
        let k = self.columns.iter().position(|c| c == name)?;
        Some(
            self.rows
                .iter()
                .map(|r| r.get(k).copied().unwrap_or(f64::NAN))
                .collect(),
        )
    }
}

pub(crate) fn load_font() -> Result<()> {
    // Registered once per process (the font bytes live as long as it).
    static LOADED: std::sync::OnceLock<std::result::Result<(), String>> = std::sync::OnceLock::new();
    LOADED
        .get_or_init(|| {
            let path = FONT_PATHS.iter().find(|p| Path::new(p).exists()).ok_or_else(|| {
                format!(
                    "no DejaVu Sans font found (looked in {}); install the Debian package fonts-dejavu-core",
                    FONT_PATHS.join(", ")
                )
            })?;
            let bytes: &'static [u8] = Box::leak(
                std::fs::read(path)
                    .map_err(|e| format!("{path}: {e}"))?
                    .into_boxed_slice(),
            );
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| format!("{path}: not a usable font"))
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// Render into a temporary PNG and rename it into place.
pub(crate) fn png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<()>,
) -> Result<()> {
    // The backend takes the format from the extension: a hidden temporary
    // name that still ends in .png.
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("figure.png");
    let tmp = path.with_file_name(format!(".{name}.tmp.png"));
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        draw(root.clone())?;
        root.present().map_err(|e| anyhow!("{}: {e}", path.display()))?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// Error against cost on log–log axes, each point labelled (label, cost,
/// error, 95% half-width or NaN, on the front), its interval drawn, the
/// Pareto front joined; errors of exactly 0 are drawn at the axis floor,
/// as the caption says.
pub(crate) fn pareto_figure(
    path: &Path,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    points: &[(String, f64, f64, f64, bool)],
) -> Result<()> {
    load_font()?;
    let positive: Vec<f64> = points
        .iter()
        .map(|p| p.2)
        .filter(|e| *e > 0.0 && e.is_finite())
        .collect();
    let floor = positive.iter().copied().fold(f64::INFINITY, f64::min).min(1.0) * 0.1;
    let floor = if floor.is_finite() { floor.max(1e-300) } else { 1e-16 };
    let zero_drawn = points.iter().any(|p| p.2 == 0.0);
    let pts: Vec<(String, f64, f64, bool)> = points
        .iter()
        .filter(|p| p.1 > 0.0 && p.1.is_finite() && p.2.is_finite())
        .map(|p| (p.0.clone(), p.1.log10(), p.2.max(floor).log10(), p.4))
        .collect();
    // Intervals in log10: (x, low, high).
    let bars: Vec<(f64, f64, f64)> = points
        .iter()
        .filter(|p| p.1 > 0.0 && p.1.is_finite() && p.2.is_finite() && p.3.is_finite() && p.3 > 0.0)
        .map(|p| (p.1.log10(), (p.2 - p.3).max(floor).log10(), (p.2 + p.3).log10()))
        .collect();
    let xs: Vec<f64> = pts.iter().map(|p| p.1).collect();
    let ys: Vec<f64> = pts.iter().map(|p| p.2).chain(bars.iter().map(|b| b.2)).collect();
    let pad = |(a, b): (f64, f64)| {
        let w = (b - a).max(0.5);
        (a - 0.15 * w, b + 0.35 * w)
    };
    let ((x0, x1), (y0, y1)) = (pad(range(&xs)), pad(range(&ys)));
    png(path, (900, 650), |root| {
        let caption = if zero_drawn {
            format!("{title} (error 0 drawn at {floor:.2e})")
        } else {
            title.to_string()
        };
        let mut c = ChartBuilder::on(&root)
            .caption(caption, ("sans-serif", 20))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(75)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| anyhow!("{e}"))?;
        let fmt = |v: &f64| format!("{:.1e}", 10f64.powf(*v));
        c.configure_mesh()
            .x_desc(xlabel)
            .y_desc(ylabel)
            .x_label_formatter(&fmt)
            .y_label_formatter(&fmt)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        let mut front: Vec<(f64, f64)> = pts.iter().filter(|p| p.3).map(|p| (p.1, p.2)).collect();
        front.sort_by(|a, b| a.0.total_cmp(&b.0));
        let front_line = front.clone();
        let red = RGBColor(200, 30, 30);
        c.draw_series(LineSeries::new(front, red.stroke_width(2)))
            .map_err(|e| anyhow!("{e}"))?
            .label("Pareto front")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], red.stroke_width(2)));
        for (x, lo, hi) in &bars {
            c.draw_series(LineSeries::new(
                vec![(*x, *lo), (*x, *hi)],
                RGBColor(120, 120, 120).stroke_width(2),
            ))
            .map_err(|e| anyhow!("{e}"))?;
        }
        for (label, x, y, on) in &pts {
            let col = if *on { red } else { RGBColor(60, 60, 60) };
            c.draw_series(std::iter::once(Circle::new((*x, *y), 5, col.filled())))
                .map_err(|e| anyhow!("{e}"))?;
            c.draw_series(std::iter::once(Text::new(
                label.clone(),
                (*x, *y),
                ("sans-serif", 13)
                    .into_font()
                    .color(&col)
                    .pos(plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Left,
                        plotters::style::text_anchor::VPos::Bottom,
                    )),
            )))
            .map_err(|e| anyhow!("{e}"))?;
        }
        // The labelled points as symbols, the front as a line.
        let data = [pts.iter().map(|p| (p.1, p.2)).collect(), front_line];
        let (pos, _) = crate::charts::legend_position(&c, &data, &["Pareto front"], 1);
        c.configure_series_labels()
            .position(pos)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        Ok(())
    })
}

/// One figure from a statistics table: the columns `ys` (label, column,
/// colour) against `x`, added to `figures`; nothing when the table is
/// absent.
#[allow(clippy::too_many_arguments)]
fn table_figure(
    table: &Path,
    png_path: &Path,
    title: &str,
    (x, xlabel): (&str, &str),
    ys: &[(&str, &str, RGBColor)],
    log_y: bool,
    counts: Option<(&str, &str)>,
    interval: Option<&str>,
    caption: String,
    figures: &mut Vec<(String, String)>,
) -> Result<()> {
    let Ok(t) = Table::read(table) else {
        return Ok(());
    };
    let xv = t.col(x).unwrap_or_default();
    let cols: Vec<Vec<f64>> = ys.iter().map(|(_, c, _)| t.col(c).unwrap_or_default()).collect();
    let mut series: Vec<(&str, &[f64], &[f64], RGBColor)> = ys
        .iter()
        .zip(&cols)
        .map(|((label, _, colour), v)| (*label, xv.as_slice(), v.as_slice(), *colour))
        .collect();
    // The first series' 95% batch-means interval, as its two bounds.
    let bounds: Option<[Vec<f64>; 2]> = interval.and_then(|c| t.col(c)).map(|ci| {
        let y = &cols[0];
        [-1.0, 1.0].map(|sgn| y.iter().zip(&ci).map(|(m, h)| m + sgn * h).collect())
    });
    let grey = RGBColor(150, 150, 150);
    if let Some([lo, hi]) = &bounds {
        series.push(("95% interval (batch means)", xv.as_slice(), hi.as_slice(), grey));
        series.push(("", xv.as_slice(), lo.as_slice(), grey));
    }
    // Below the curves, what each bin averages over (log scale).
    let n = counts.and_then(|(c, label)| t.col(c).map(|v| (v, label)));
    let height = if n.is_some() { 820 } else { 600 };
    png(png_path, (800, height), |root| match &n {
        Some((v, label)) => {
            let (top, bottom) = root.split_vertically(580);
            line_chart(&top, title, xlabel, &series, log_y)?;
            line_chart(
                &bottom,
                label,
                xlabel,
                &[(*label, xv.as_slice(), v.as_slice(), BLACK)],
                true,
            )
        }
        None => line_chart(&root, title, xlabel, &series, log_y),
    })?;
    let name = png_path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    figures.push((name.to_string(), caption));
    Ok(())
}

/// A diverging blue–white–red colour for t in [0, 1].
fn colour(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let (r, g, b) = if t < 0.5 {
        let s = t / 0.5;
        (s, s, 1.0)
    } else {
        let s = (1.0 - t) / 0.5;
        (1.0, s, s)
    };
    RGBColor((255.0 * r) as u8, (255.0 * g) as u8, (255.0 * b) as u8)
}

/// The last field snapshot: its cells [nx, ny, nz] and the HDF5 file.
pub(crate) fn last_fields(run: &Path) -> Result<Option<([usize; 3], hdf5::File, PathBuf)>> {
    let dir = run.join("fields");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(None);
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "h5"))
        .collect();
    files.sort();
    let Some(f) = files.last() else {
        return Ok(None);
    };
    let h = hdf5::File::open(f).map_err(|e| anyhow!("{}: {e}", f.display()))?;
    let shape = h
        .dataset("alpha_p")
        .map_err(|e| anyhow!("{}: alpha_p: {e}", f.display()))?
        .shape();
    if shape.len() != 3 {
        bail!("{}: alpha_p has shape {shape:?}, expected [nz, ny, nx]", f.display());
    }
    Ok(Some(([shape[2], shape[1], shape[0]], h, f.clone())))
}

/// A dataset of the snapshot (None when absent).
pub(crate) fn dataset(h: &hdf5::File, f: &Path, name: &str) -> Result<Option<Vec<f64>>> {
    if !h.link_exists(name) {
        return Ok(None);
    }
    h.dataset(name)
        .and_then(|d| d.read_raw::<f64>())
        .map(Some)
        .map_err(|e| anyhow!("{}: {name}: {e}", f.display()))
}

/// The gravity axis (0, 1 or 2) and sign from the run's case.toml.
fn gravity_axis(case: &toml::Table) -> (usize, f64) {
    let dir: Vec<f64> = case
        .get("scene")
        .and_then(|s| s.get("gravity_direction"))
        .and_then(|v| v.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_float().or(x.as_integer().map(|i| i as f64)))
                .collect()
        })
        .unwrap_or_else(|| vec![-1.0, 0.0, 0.0]);
    let k = (0..dir.len().min(3))
        .max_by(|&a, &b| dir[a].abs().total_cmp(&dir[b].abs()))
        .unwrap_or(0);
    (
        k,
        if dir.get(k).copied().unwrap_or(-1.0) < 0.0 {
            -1.0
        } else {
            1.0
        },
    )
}

/// Panels of one mid plane (z = nz/2), stacked: each a title and a colour
/// value in [0, 1] per plane cell (x fastest); the cluster boundary
/// αp = 3⟨αp⟩ is outlined in black on every panel.
fn plane_figure(path: &Path, cells: [usize; 3], alpha: &[f64], panels: &[(String, Vec<f64>)]) -> Result<()> {
    let [nx, ny, nz] = cells;
    let k = nz / 2;
    let mean = alpha.iter().sum::<f64>() / alpha.len().max(1) as f64;
    let idx = |i: usize, j: usize| i + nx * (j + ny * k);
    let scale = (900 / nx.max(ny)).max(2) as u32;
    let (wpx, hpx) = (nx as u32 * scale, ny as u32 * scale);
    let np = panels.len() as u32;
    png(path, (wpx + 40, np * (hpx + 60)), |root| {
        let areas = root.split_evenly((panels.len(), 1));
        for (area, (title, value)) in areas.iter().zip(panels) {
            area.draw(&Text::new(
                format!("{title}, mid plane z = {k}"),
                (10, 8),
                ("sans-serif", 18),
            ))
            .map_err(|e| anyhow!("{e}"))?;
            for j in 0..ny {
                for i in 0..nx {
                    let (x, y) = (
                        20 + (i as u32 * scale) as i32,
                        40 + ((ny - 1 - j) as u32 * scale) as i32,
                    );
                    let dense = |i: usize, j: usize| alpha[idx(i, j)] >= 3.0 * mean;
                    let edge = dense(i, j)
                        && [(1, 0), (nx - 1, 0), (0, 1), (0, ny - 1)]
                            .iter()
                            .any(|&(di, dj)| !dense((i + di) % nx, (j + dj) % ny));
                    let v = value[i + nx * j];
                    let c = if edge {
                        BLACK
                    } else if v.is_finite() {
                        colour(v)
                    } else {
                        RGBColor(160, 160, 160)
                    };
                    area.draw(&Rectangle::new(
                        [(x, y), (x + scale as i32, y + scale as i32)],
                        c.filled(),
                    ))
                    .map_err(|e| anyhow!("{e}"))?;
                }
            }
        }
        Ok(())
    })
}

/// The mid plane of a scalar field (x fastest).
fn plane(cells: [usize; 3], v: &[f64]) -> Vec<f64> {
    let [nx, ny, nz] = cells;
    v[nx * ny * (nz / 2)..nx * ny * (nz / 2 + 1)].to_vec()
}

/// The largest finite |v|, or a tiny positive number.
fn abs_max(v: &[f64]) -> f64 {
    v.iter()
        .filter(|x| x.is_finite())
        .fold(0.0f64, |a, b| a.max(b.abs()))
        .max(1e-300)
}

/// The `q` quantile of the finite |v| (a tiny positive number if none).
fn percentile(v: &[f64], q: f64) -> f64 {
    let mut a: Vec<f64> = v.iter().filter(|x| x.is_finite()).map(|x| x.abs()).collect();
    if a.is_empty() {
        return 1e-300;
    }
    a.sort_by(f64::total_cmp);
    a[((a.len() - 1) as f64 * q).round() as usize].max(1e-300)
}

/// Fig. 1 and, when the statistics model wrote them, Fig. 4a/4b: planes of
/// the last field snapshot.
fn plane_figures(
    run: &Path,
    out: &Path,
    g_axis: usize,
    g_sign: f64,
    figures: &mut Vec<(String, String)>,
) -> Result<()> {
    let Some((cells, h, f)) = last_fields(run)? else {
        return Ok(());
    };
    let alpha = dataset(&h, &f, "alpha_p")?.unwrap_or_default();
    let vel = dataset(&h, &f, "fluid_velocity")?.unwrap_or_default();
    let n = cells.iter().product::<usize>();
    if alpha.len() != n || vel.len() != 3 * n {
        bail!(
            "{}: alpha_p / fluid_velocity do not match the mesh {cells:?}",
            f.display()
        );
    }
    let mean = alpha.iter().sum::<f64>() / n as f64;
    // Vertical fluid velocity: along −g (upward positive).
    let w: Vec<f64> = (0..n).map(|m| -g_sign * vel[3 * m + g_axis]).collect();
    let (wp, wmax) = (plane(cells, &w), abs_max(&w));
    plane_figure(
        &out.join("fig1_slice.png"),
        cells,
        &alpha,
        &[
            (
                "alpha_p / <alpha_p> (0 to 6; outlined: >= 3)".into(),
                plane(cells, &alpha).iter().map(|a| a / mean / 6.0).collect(),
            ),
            (
                format!("fluid velocity against gravity (+-{wmax:.3})"),
                wp.iter().map(|v| 0.5 + 0.5 * v / wmax).collect(),
            ),
        ],
    )?;
    figures.push((
        "fig1_slice.png".into(),
        "Fig. 1 analogue: alpha_p and the vertical fluid velocity on the mid plane (last snapshot)".into(),
    ));
    if let (Some(theta), Some(div)) = (dataset(&h, &f, "theta")?, dataset(&h, &f, "div_up")?) {
        if theta.len() != n || div.len() != n {
            bail!("{}: theta / div_up do not match the mesh {cells:?}", f.display());
        }
        // Θ ≥ 0 and skewed: white to red up to its 95th percentile; ∇·ũ
        // blue-white-red within its 99th percentile of |·|.
        let (tmax, dmax) = (percentile(&theta, 0.95), percentile(&div, 0.99));
        plane_figure(
            &out.join("fig4_planes.png"),
            cells,
            &alpha,
            &[
                (
                    format!("(a) Theta (white 0 to red {tmax:.2e}, its 95th percentile; grey: undefined)"),
                    plane(cells, &theta)
                        .iter()
                        .map(|t| 0.5 + 0.5 * (t / tmax).min(1.0))
                        .collect(),
                ),
                (
                    format!("(b) div of the filtered particle velocity (+-{dmax:.2e}; blue: compressing)"),
                    plane(cells, &div).iter().map(|d| 0.5 + 0.5 * d / dmax).collect(),
                ),
            ],
        )?;
        figures.push((
            "fig4_planes.png".into(),
            "Fig. 4 analogue: Theta (eq. 3.3) and the divergence of u_p filtered by eq. 2.5, from the adaptive filter on the mid plane, alpha_p = 3<alpha_p> outlined (last snapshot)".into(),
        ));
    }
    Ok(())
}

/// Build the report of the run in `run`; returns the report directory.
pub fn report(run: &Path) -> Result<PathBuf> {
    let monitor = run.join("monitor.csv");
    if !monitor.exists() {
        bail!("{}: not a run directory (no monitor.csv)", run.display());
    }
    load_font()?;
    let out = run.join("report");
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let case_text = std::fs::read_to_string(run.join("case.toml")).unwrap_or_default();
    let case: toml::Table = case_text.parse().unwrap_or_default();
    let (g_axis, g_sign) = gravity_axis(&case);
    let mut figures: Vec<(String, String)> = Vec::new();

    // Monitors.
    let m = Table::read(&monitor)?;
    let t = m
        .col("time")
        .ok_or_else(|| anyhow!("{}: no time column", monitor.display()))?;
    png(&out.join("monitors.png"), (1200, 800), |root| {
        let areas = root.split_evenly((2, 2));
        let axis = ["x", "y", "z"][g_axis];
        let var = m.col("alpha_p_var").unwrap_or_default();
        let v0 = var.iter().copied().find(|v| *v > 0.0).unwrap_or(1.0);
        let var_rel: Vec<f64> = var.iter().map(|v| v / v0).collect();
        let ke = m.col("fluid_ke").unwrap_or_default();
        let up = m.col(&format!("up_mean_{axis}")).unwrap_or_default();
        let bf = m.col(&format!("body_force_{axis}")).unwrap_or_default();
        let up_name = format!("mean particle velocity, {axis}");
        let bf_name = format!("mean pressure gradient, {axis}");
        let panels: [(&str, &[f64]); 4] = [
            ("Var[alpha_p] / Var at t = 0", &var_rel),
            ("fluid kinetic energy", &ke),
            (up_name.as_str(), &up),
            (bf_name.as_str(), &bf),
        ];
        for (area, (name, y)) in areas.iter().zip(panels) {
            line_chart(area, name, "time", &[(name, &t, y, BLUE)], false)?;
        }
        Ok(())
    })?;
    figures.push(("monitors.png".into(), "Monitor time series (stationarity)".into()));

    // Fig. 1 and Fig. 4a/4b analogues.
    plane_figures(run, &out, g_axis, g_sign, &mut figures)?;

    // Stationarity, recomputed from the monitor with the case's window.
    let out_tab = case.get("output").and_then(|o| o.as_table());
    let num = |k: &str, d: f64| {
        out_tab
            .and_then(|o| o.get(k))
            .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
            .unwrap_or(d)
    };
    let (window, tol) = (num("stationarity_window", 10.0), num("stationarity_tolerance", 0.05));
    let axis = ["x", "y", "z"][g_axis];
    let cols = [
        m.col("alpha_p_var"),
        m.col("fluid_ke"),
        m.col(&format!("up_mean_{axis}")),
        m.col(&format!("body_force_{axis}")),
    ];
    let mut st = mesoflow::output::Stationarity::new(window, tol);
    for (k, &tt) in t.iter().enumerate() {
        let q = [0, 1, 2, 3].map(|c| {
            let v = cols[c].as_ref().and_then(|v| v.get(k)).copied().unwrap_or(0.0);
            if c >= 2 {
                g_sign * v
            } else {
                v
            }
        });
        st.push(tt, q);
    }
    let stationarity = match st.since {
        Some(s) => format!(
            "by the drift criterion, stationary since t = {s:.3} (windowed means of Var[alpha_p], fluid KE, mean particle velocity and pressure gradient along gravity drift by less than {tol} over {window}; recomputed from monitor.csv)"
        ),
        None => format!(
            "by the drift criterion, not stationary at the end (the halves of the last {window} differ by more than {tol} in some monitored mean; a precision criterion, which a small box's fluctuations can exceed for ever; the statistics window's own test is below)"
        ),
    };

    // Every statistics figure says which window it averages and whether the
    // run was stationary there (the halves test on the monitors).
    let stats = run.join("stats");
    let summary_table = Table::read(&stats.join(crate::cit_names::SUMMARY)).ok();
    let names = [
        "Var[alpha_p]".to_string(),
        "fluid kinetic energy".to_string(),
        format!("mean particle velocity along gravity ({axis})"),
        format!("mean pressure gradient along gravity ({axis})"),
    ];
    let (when, window_line) = match &summary_table {
        Some(sm) => {
            let (first, last) = (sm.first("t_first"), sm.first("t_last"));
            let verdict = verdicts::window(&t, &names, &cols, first, last);
            (
                format!(
                    "; averaged over the samples from t = {first:.3} to {last:.3} ({} samples); the run: {verdict}",
                    sm.first("samples")
                ),
                format!("t = {first:.3} to {last:.3}: {verdict}"),
            )
        }
        None => (String::new(), String::new()),
    };
    // Fig. 2 analogues from the cit statistics.
    table_figure(
        &stats.join(crate::cit_names::SLIP),
        &out.join("fig2a_slip.png"),
        "slip along gravity (u_p − u_f@p)·ĝ / (τp g), conditioned on αp",
        ("alpha_over_mean", "αp/⟨αp⟩"),
        &[("slip", "slip", BLUE)],
        false,
        Some(("blocks", "blocks per bin, all samples")),
        Some("slip_ci95"),
        format!("Fig. 2a analogue: the slip along gravity in units of τp g, conditioned on αp/⟨αp⟩ (blocks; grey: its 95% batch-means interval; the counts below){when}"),
        &mut figures,
    )?;
    table_figure(
        &stats.join(crate::cit_names::ALPHA_PDF),
        &out.join("fig2b_pdf.png"),
        "PDF of αp/⟨αp⟩ (blocks)",
        ("alpha_over_mean", "αp/⟨αp⟩"),
        &[
            ("simulation", "pdf", BLACK),
            ("Poisson", "poisson", BLUE),
            ("log-normal", "lognormal", RED),
        ],
        true,
        None,
        None,
        format!("Fig. 2b analogue: the PDF of αp/⟨αp⟩ on blocks, with its Poisson and log-normal references{when}"),
        &mut figures,
    )?;
    if let (Ok(lag), Ok(eul)) = (
        Table::read(&stats.join(crate::cit_names::RDF)),
        Table::read(&stats.join(crate::cit_names::RDF_EULER)),
    ) {
        // Streamwise (along gravity) and one spanwise axis.
        let span = (g_axis + 1) % 3;
        let pick = |t: &Table, axis: usize, col: &str| -> (Vec<f64>, Vec<f64>) {
            let (a, r, v) = (
                t.col("axis").unwrap_or_default(),
                t.col("r").unwrap_or_default(),
                t.col(col).unwrap_or_default(),
            );
            (0..a.len())
                .filter(|&k| a[k] as usize == axis && r[k] > 0.0)
                .map(|k| (r[k], v[k]))
                .unzip()
        };
        let (rs, gs) = pick(&lag, g_axis, "g0");
        let (rp, gp) = pick(&lag, span, "g0");
        let (es, egs) = pick(&eul, g_axis, "g0");
        let (ep, egp) = pick(&eul, span, "g0");
        let (_, rrs) = pick(&lag, g_axis, "R");
        let (_, rrp) = pick(&lag, span, "R");
        // The adaptive filter's Eulerian statistics (eqs. 3.7–3.8), if sampled.
        let field = Table::read(&stats.join(crate::cit_names::RDF_FIELD)).ok();
        let empty = || (Vec::new(), Vec::new());
        let (fs, fgs) = field.as_ref().map(|t| pick(t, g_axis, "g0")).unwrap_or_else(empty);
        let (fp, fgp) = field.as_ref().map(|t| pick(t, span, "g0")).unwrap_or_else(empty);
        let (_, frs) = field.as_ref().map(|t| pick(t, g_axis, "R")).unwrap_or_else(empty);
        let (_, frp) = field.as_ref().map(|t| pick(t, span, "R")).unwrap_or_else(empty);
        // Lengths in the case's unit: ℒ = τp² g in dimensionless cases.
        let r_label = match case.get("scene").and_then(|s| s.get("units")).and_then(|u| u.as_str()) {
            Some("dimensionless") => "r/ℒ (ℒ = τp² g)",
            _ => "r (m)",
        };
        png(&out.join("fig3_two_point.png"), (1200, 500), |root| {
            let (a, b) = root.split_horizontally(600);
            marked_chart(
                &a,
                "r.d.f. g0(r): Lagrangian (symbols) and Eulerian (lines)",
                r_label,
                &[
                    ("Lagrangian, streamwise", &rs, &gs, BLACK),
                    ("Lagrangian, spanwise", &rp, &gp, BLUE),
                    ("Eulerian (coupling filter), streamwise", &es, &egs, RED),
                    ("Eulerian (coupling filter), spanwise", &ep, &egp, MAGENTA),
                    ("Eulerian (adaptive filter), streamwise", &fs, &fgs, GREEN),
                    ("Eulerian (adaptive filter), spanwise", &fp, &fgp, CYAN),
                ],
                2,
                false,
            )?;
            marked_chart(
                &b,
                "velocity correlation R(r): Lagrangian (symbols), Eulerian (lines)",
                r_label,
                &[
                    ("Lagrangian, streamwise", &rs, &rrs, BLACK),
                    ("Lagrangian, spanwise", &rp, &rrp, BLUE),
                    ("Eulerian (adaptive filter), streamwise", &fs, &frs, GREEN),
                    ("Eulerian (adaptive filter), spanwise", &fp, &frp, CYAN),
                ],
                2,
                false,
            )
        })?;
        figures.push((
            "fig3_two_point.png".into(),
            format!("Fig. 3 analogue: two-point statistics, streamwise and spanwise, the Lagrangian (pairs of particles) beside the Eulerian (filtered fields){when}"),
        ));
    }
    // The adaptive filter's Θ when present, by the paper's estimator (eq.
    // 3.3) with the linear fit's beside it; else the blocks'.
    let adaptive = stats.join(crate::cit_names::ADAPTIVE_THETA).exists();
    let (theta_file, theta_how, series, count, ci) = if adaptive {
        (
            crate::cit_names::ADAPTIVE_THETA,
            "the adaptive filter of eq. 3.4 at a subset of the particles; Θ by eq. 3.3 with ũp of eq. 2.5 (columns theta_eq33*), and the kernel-weighted linear fit's unbiased residual (theta_fit) in green",
            vec![
                ("eq. 3.3, all", "theta_eq33", BLACK),
                ("eq. 3.3, ∇·ũp < 0", "theta_eq33_compressing", RED),
                ("eq. 3.3, ∇·ũp > 0", "theta_eq33_expanding", BLUE),
                ("linear fit, all", "theta_fit", GREEN),
            ],
            "particles_eq33",
            "theta_eq33_ci95",
        )
    } else {
        (
            crate::cit_names::THETA,
            "blocks of cells; Θ the unbiased residual of the block's linear fit",
            vec![
                ("all", "theta", BLACK),
                ("∇·ũp < 0", "theta_compressing", RED),
                ("∇·ũp > 0", "theta_expanding", BLUE),
            ],
            "blocks",
            "theta_ci95",
        )
    };
    table_figure(
        &stats.join(theta_file),
        &out.join("fig4_theta.png"),
        "granular temperature Θ conditioned on αp",
        ("alpha_over_mean", "αp/⟨αp⟩"),
        &series,
        false,
        Some((count, "evaluations per bin, all samples")),
        Some(ci),
        format!(
            "Fig. 4 analogue: Θ conditioned on αp/⟨αp⟩ and on the sign of ∇·ũp ({theta_how}; grey: the 95% batch-means interval of the first; the counts below){when}"
        ),
        &mut figures,
    )?;

    // The page.
    let summary: HashMap<String, serde_json::Value> = std::fs::read_to_string(run.join("summary.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default();
    let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
    let mut html = String::from("<!doctype html><meta charset=\"utf-8\"><title>mesoflow report</title>\n");
    html.push_str(&format!(
        "<h1>mesoflow report: {}</h1>\n",
        esc(&run.display().to_string())
    ));
    for key in ["status", "steps", "time", "wall_time_s", "threads"] {
        if let Some(v) = summary.get(key) {
            html.push_str(&format!("<p><b>{key}</b>: {}</p>\n", esc(&v.to_string())));
        }
    }
    if !window_line.is_empty() {
        html.push_str(&format!("<p><b>statistics window</b>: {}</p>\n", esc(&window_line)));
    }
    html.push_str(&format!("<p><b>stationarity</b>: {}</p>\n", esc(&stationarity)));
    if let Some(s) = &summary_table {
        let names = [
            ("var_alpha_over_mean2", "Var[alpha_p]/mean^2 (blocks)"),
            ("ks_poisson", "KS to Poisson"),
            ("ks_lognormal", "KS to log-normal"),
            ("kappa_p", "kappa_p"),
            ("k_p", "k_p"),
            ("theta_p", "<Theta>_p"),
        ];
        html.push_str(&format!(
            "<h2>Time averages (95% batch-means intervals)</h2><p>over the samples from t = {:.4} to {:.4} ({} samples)</p><table border=1><tr><th>quantity<th>mean<th>+-</tr>\n",
            s.first("t_first"),
            s.first("t_last"),
            s.first("samples")
        ));
        for (key, name) in names {
            html.push_str(&format!(
                "<tr><td>{name}<td>{:.4e}<td>{:.2e}</tr>\n",
                s.first(&format!("{key}_mean")),
                s.first(&format!("{key}_ci95"))
            ));
        }
        html.push_str("</table>\n");
        html.push_str(&adaptive_split(s));
        let found = findings::findings(&stats, g_axis);
        if !found.is_empty() {
            write_atomic(
                &out.join("findings.md"),
                findings::markdown(&found, &format!("Statistics window {window_line}")).as_bytes(),
            )?;
            html.push_str("<h2>The paper's findings on this run (also findings.md)</h2><table border=1><tr><th>finding (CDF 2014)<th>measure<th>this run (95% interval)<th>holds</tr>\n");
            for f in &found {
                html.push_str(&format!(
                    "<tr><td>{}<td>{}<td>{}<td>{}</tr>\n",
                    esc(f.claim),
                    esc(&f.measure),
                    esc(&f.value),
                    f.holds
                ));
            }
            html.push_str("</table>\n");
        }
    }
    for (file, caption) in &figures {
        html.push_str(&format!(
            "<h2>{}</h2><img src=\"{file}\" style=\"max-width:100%\">\n",
            esc(caption)
        ));
    }
    html.push_str(&format!("<h2>Case as run</h2><pre>{}</pre>\n", esc(&case_text)));
    write_atomic(&out.join("index.html"), html.as_bytes())?;
    Ok(out)
}
