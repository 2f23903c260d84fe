//! Fig. 1 (velocity tracking errors) and Fig. 2 (3-D trajectories with the square at a few
//! instants) of the paper, as PNG and SVG, drawn with `plotters` and an embedded font so that no
//! system font library is needed.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::Sample;

const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
const COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is compiled in; a failure here is a broken asset, not a runtime condition.
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES)
            .unwrap_or_else(|_| panic!("embedded DejaVuSans.ttf is not a valid font"));
    });
}

type PlotResult = Result<(), String>;

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// Writes `stem.png` and `stem.svg` of Fig. 1 and Fig. 2 into `dir`; returns the paths.
pub fn write_figures(
    dir: &Path,
    names: &[String],
    samples: &[Sample],
) -> Result<Vec<std::path::PathBuf>, String> {
    register_font();
    let mut out = Vec::new();
    let size = (1200, 900);
    let fig1_png = dir.join("fig1_velocity_errors.png");
    fig1(
        BitMapBackend::new(&fig1_png, size).into_drawing_area(),
        names,
        samples,
    )?;
    let fig1_svg = dir.join("fig1_velocity_errors.svg");
    fig1(
        SVGBackend::new(&fig1_svg, size).into_drawing_area(),
        names,
        samples,
    )?;
    let fig2_png = dir.join("fig2_formation_3d.png");
    fig2(
        BitMapBackend::new(&fig2_png, size).into_drawing_area(),
        names,
        samples,
    )?;
    let fig2_svg = dir.join("fig2_formation_3d.svg");
    fig2(
        SVGBackend::new(&fig2_svg, size).into_drawing_area(),
        names,
        samples,
    )?;
    out.extend([fig1_png, fig1_svg, fig2_png, fig2_svg]);
    Ok(out)
}

/// Fig. 1: the three components of `v_j − v_d` for each vehicle, one panel per vehicle.
fn fig1<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    names: &[String],
    samples: &[Sample],
) -> PlotResult {
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(50);
    title
        .titled(
            "Fig. 1. Velocity tracking errors v_j − v_d for the four aircraft",
            (FONT, 26),
        )
        .map_err(err)?;
    let n = names.len();
    let cols = if n > 1 { 2 } else { 1 };
    let rows = n.div_ceil(cols);
    let panels = body.split_evenly((rows, cols));
    let t_end = samples.last().map_or(1.0, |s| s.t_s);
    for (j, panel) in panels.iter().enumerate().take(n) {
        let errs: Vec<(f64, [f64; 3])> = samples
            .iter()
            .map(|s| {
                let e = s.vehicles[j].v_mps - s.v_d_mps;
                (s.t_s, [e.x, e.y, e.z])
            })
            .collect();
        let (lo, hi) = errs
            .iter()
            .flat_map(|(_, e)| e.iter())
            .fold((0.0f64, 0.0f64), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        let pad = 0.05 * (hi - lo).max(1e-6);
        let mut chart = ChartBuilder::on(panel)
            .caption(names[j].as_str(), (FONT, 20))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("t (s)")
            .y_desc("v − v_d (m/s)")
            .label_style((FONT, 14))
            .draw()
            .map_err(err)?;
        for (c, axis) in ["x (north)", "y (east)", "z (down)"].iter().enumerate() {
            let color = COLORS[c];
            chart
                .draw_series(LineSeries::new(
                    errs.iter().map(|(t, e)| (*t, e[c])),
                    color.stroke_width(2),
                ))
                .map_err(err)?
                .label(*axis)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .label_font((FONT, 14))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)
}

/// Fig. 2: 3-D trajectories (north, east, up = −z) with the formation polygon drawn at a few
/// instants.
fn fig2<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    names: &[String],
    samples: &[Sample],
) -> PlotResult {
    root.fill(&WHITE).map_err(err)?;
    let n = names.len();
    let pts = |s: &Sample, j: usize| {
        let p = s.vehicles[j].p_m;
        (p.x, -p.z, p.y)
    };
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for s in samples {
        for j in 0..n {
            let (a, b, c) = pts(s, j);
            for (i, x) in [a, b, c].into_iter().enumerate() {
                lo[i] = lo[i].min(x);
                hi[i] = hi[i].max(x);
            }
        }
    }
    let range = |i: usize| {
        let pad = 0.05 * (hi[i] - lo[i]).max(1.0);
        (lo[i] - pad)..(hi[i] + pad)
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Fig. 2. VTOL aircraft formation (north, east, up = −z; m)",
            (FONT, 26),
        )
        .margin(20)
        .build_cartesian_3d(range(0), range(1), range(2))
        .map_err(err)?;
    chart.with_projection(|mut pb| {
        pb.yaw = 0.6;
        pb.pitch = 0.35;
        pb.scale = 0.85;
        pb.into_matrix()
    });
    chart
        .configure_axes()
        .label_style((FONT, 14))
        .light_grid_style(BLACK.mix(0.1))
        .max_light_lines(3)
        .draw()
        .map_err(err)?;
    for j in 0..n {
        let color = COLORS[j % COLORS.len()];
        chart
            .draw_series(LineSeries::new(
                samples.iter().map(|s| pts(s, j)),
                color.stroke_width(2),
            ))
            .map_err(err)?
            .label(names[j].as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    if let Some(last) = samples.last() {
        let instants = 7;
        for k in 0..instants {
            let t = last.t_s * k as f64 / (instants - 1) as f64;
            let s = samples
                .iter()
                .min_by(|a, b| (a.t_s - t).abs().total_cmp(&(b.t_s - t).abs()))
                .unwrap_or(last);
            let mut poly: Vec<(f64, f64, f64)> = (0..n).map(|j| pts(s, j)).collect();
            poly.push(poly[0]);
            chart
                .draw_series(LineSeries::new(
                    poly.clone(),
                    BLACK.mix(0.6).stroke_width(1),
                ))
                .map_err(err)?;
            chart
                .draw_series(
                    poly[..n]
                        .iter()
                        .enumerate()
                        .map(|(j, p)| Circle::new(*p, 4, COLORS[j % COLORS.len()].filled())),
                )
                .map_err(err)?;
        }
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 16))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}
