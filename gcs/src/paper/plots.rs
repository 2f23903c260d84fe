//! Fig. 1 (velocity tracking errors) and Fig. 2 (3-D trajectories with the square at a few
//! instants) of the paper, as PNG and SVG, drawn with `plotters` and an embedded font so that no
//! system font library is needed.
//!
//! Two things keep the curves smooth. First, a run records thousands of samples per vehicle, far
//! more than there are pixels along a curve; `plotters` strokes a wide polyline as one polygon
//! with mitred joins, and the sub-pixel zig-zag of pixel-snapped neighbouring samples turns those
//! joins into spikes (the "hairy" lines). So each curve is thinned in screen space first: a point
//! is kept only once it lies [`MIN_SEGMENT_PX`] from the last one kept. Second, the bitmap backend
//! does not anti-alias, so the PNGs are drawn [`SUPERSAMPLE`] times larger (every size scaled to
//! match) and box-filtered down. The SVGs are drawn at scale 1; their viewers anti-alias.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::Sample;

const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
const COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];
/// Size of every figure, pixels.
const SIZE: (u32, u32) = (1200, 900);
/// The PNGs are rendered this many times larger in each direction, then averaged down.
const SUPERSAMPLE: u32 = 3;
/// Shortest segment of a drawn curve, in pixels of the final image.
const MIN_SEGMENT_PX: f64 = 1.5;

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
    let fig1_png = dir.join("fig1_velocity_errors.png");
    write_png(&fig1_png, |root, s| fig1(root, s, names, samples))?;
    let fig1_svg = dir.join("fig1_velocity_errors.svg");
    fig1(
        SVGBackend::new(&fig1_svg, SIZE).into_drawing_area(),
        1,
        names,
        samples,
    )?;
    let fig2_png = dir.join("fig2_formation_3d.png");
    write_png(&fig2_png, |root, s| fig2(root, s, true, names, samples))?;
    let fig2_svg = dir.join("fig2_formation_3d.svg");
    fig2(
        SVGBackend::new(&fig2_svg, SIZE).into_drawing_area(),
        1,
        false,
        names,
        samples,
    )?;
    Ok(vec![fig1_png, fig1_svg, fig2_png, fig2_svg])
}

/// Draws a figure `SUPERSAMPLE` times larger into memory with `draw(area, scale)`, averages each
/// `SUPERSAMPLE`² block of pixels into one and writes the result as a PNG of [`SIZE`].
fn write_png<F>(path: &Path, draw: F) -> PlotResult
where
    F: for<'b> FnOnce(DrawingArea<BitMapBackend<'b>, Shift>, u32) -> PlotResult,
{
    let s = SUPERSAMPLE;
    let big_size = (SIZE.0 * s, SIZE.1 * s);
    let mut big = vec![0u8; 3 * (big_size.0 * big_size.1) as usize];
    draw(
        BitMapBackend::with_buffer(&mut big, big_size).into_drawing_area(),
        s,
    )?;
    let small = box_downsample(&big, big_size, s);
    let mut png = BitMapBackend::new(path, SIZE);
    png.blit_bitmap((0, 0), SIZE, &small).map_err(err)?;
    png.present().map_err(err)
}

/// Averages every `s × s` block of an RGB image of `(w, h)` pixels (both multiples of `s`).
fn box_downsample(rgb: &[u8], (w, h): (u32, u32), s: u32) -> Vec<u8> {
    let (w, h, s) = (w as usize, h as usize, s as usize);
    let (sw, sh) = (w / s, h / s);
    let mut out = vec![0u8; 3 * sw * sh];
    let mut acc = vec![0u32; 3 * sw];
    let n = (s * s) as u32;
    for oy in 0..sh {
        acc.iter_mut().for_each(|a| *a = 0);
        for row in rgb[3 * w * s * oy..3 * w * s * (oy + 1)].chunks_exact(3 * w) {
            for (ox, block) in row.chunks_exact(3 * s).enumerate() {
                for px in block.chunks_exact(3) {
                    for c in 0..3 {
                        acc[3 * ox + c] += u32::from(px[c]);
                    }
                }
            }
        }
        for (o, a) in out[3 * sw * oy..3 * sw * (oy + 1)].iter_mut().zip(&acc) {
            *o = ((a + n / 2) / n) as u8;
        }
    }
    out
}

/// The points of a curve that are at least `min_px` backend pixels from the previous point kept
/// (`to_px` gives a point's pixel); the first and the last point are always kept. At the image's
/// resolution nothing visible is lost, and no segment is short enough for pixel snapping to turn
/// its direction, and so the mitre of its join, into a spike.
fn thin<T: Copy>(points: &[T], to_px: impl Fn(&T) -> (i32, i32), min_px: f64) -> Vec<T> {
    let mut kept = Vec::new();
    let mut last_px: Option<(i32, i32)> = None;
    for (i, p) in points.iter().enumerate() {
        let px = to_px(p);
        let far = last_px.is_none_or(|(x, y)| {
            let (dx, dy) = (f64::from(px.0 - x), f64::from(px.1 - y));
            dx * dx + dy * dy >= min_px * min_px
        });
        if far || i + 1 == points.len() {
            kept.push(*p);
            last_px = Some(px);
        }
    }
    kept
}

/// Fig. 1: the three components of `v_j − v_d` for each vehicle, one panel per vehicle; `s` is
/// the scale of every size (1 for the final resolution).
fn fig1<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    s: u32,
    names: &[String],
    samples: &[Sample],
) -> PlotResult {
    let k = f64::from(s);
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(50 * s);
    // Not `titled`: its top padding is a fixed 5 pixels, which would not scale with `s`.
    let title_style =
        TextStyle::from((FONT, 26.0 * k).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
    title
        .draw_text(
            "Fig. 1. Velocity tracking errors v_j − v_d for the four aircraft",
            &title_style,
            ((title.dim_in_pixel().0 / 2) as i32, 5 * s as i32),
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
            .caption(names[j].as_str(), (FONT, 20.0 * k))
            .margin(10 * s)
            .x_label_area_size(40 * s)
            .y_label_area_size(60 * s)
            .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("t (s)")
            .y_desc("v − v_d (m/s)")
            .label_style((FONT, 14.0 * k))
            .axis_desc_style((FONT, 14.0 * k))
            .axis_style(BLACK.stroke_width(s))
            .bold_line_style(BLACK.mix(0.2).stroke_width(s))
            .light_line_style(BLACK.mix(0.1).stroke_width(s))
            .set_all_tick_mark_size(5 * s)
            .draw()
            .map_err(err)?;
        let coord = chart.as_coord_spec().clone();
        for (c, axis) in ["x (north)", "y (east)", "z (down)"].iter().enumerate() {
            let color = COLORS[c];
            let curve: Vec<(f64, f64)> = errs.iter().map(|(t, e)| (*t, e[c])).collect();
            let curve = thin(&curve, |p| coord.translate(p), MIN_SEGMENT_PX * k);
            chart
                .draw_series(LineSeries::new(curve, color.stroke_width(2 * s)))
                .map_err(err)?
                .label(*axis)
                .legend(move |(x, y)| {
                    PathElement::new(
                        vec![(x, y), (x + 20 * s as i32, y)],
                        color.stroke_width(2 * s),
                    )
                });
        }
        chart
            .configure_series_labels()
            .label_font((FONT, 14.0 * k))
            .margin(10 * s)
            .legend_area_size(30 * s)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.stroke_width(s))
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)
}

/// Fig. 2: 3-D trajectories (north, east, up = −z) with the formation polygon drawn at a few
/// instants; `s` is the scale of every size (1 for the final resolution), `raster` says the
/// backend is a bitmap (whose wide lines need the care described below).
fn fig2<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    s: u32,
    raster: bool,
    names: &[String],
    samples: &[Sample],
) -> PlotResult {
    let k = f64::from(s);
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
            (FONT, 26.0 * k),
        )
        .margin(20 * s)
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
        .label_style((FONT, 14.0 * k))
        .bold_grid_style(BLACK.mix(0.2).stroke_width(s))
        .light_grid_style(BLACK.mix(0.1).stroke_width(s))
        .max_light_lines(3)
        .tick_size(5 * s as i32)
        .draw()
        .map_err(err)?;
    let coord = chart.as_coord_spec().clone();
    let to_px = |p: &(f64, f64, f64)| coord.translate(p);
    for j in 0..n {
        let color = COLORS[j % COLORS.len()];
        let style = color.stroke_width(2 * s);
        let path: Vec<(f64, f64, f64)> = samples.iter().map(|s| pts(s, j)).collect();
        let path = thin(&path, to_px, MIN_SEGMENT_PX * k);
        let series = if raster {
            // A wide polyline is filled as one polygon (even-odd), so where a trajectory doubles
            // back over itself its two strokes would cancel into gaps: draw each segment as its
            // own polygon instead, with a dot of the line's width at every joint (round joins).
            chart
                .draw_series(path.iter().map(|p| Circle::new(*p, s, color.filled())))
                .map_err(err)?;
            chart.draw_series(
                path.windows(2)
                    .map(|w| PathElement::new(vec![w[0], w[1]], style)),
            )
        } else {
            chart.draw_series(LineSeries::new(path, style))
        };
        series
            .map_err(err)?
            .label(names[j].as_str())
            .legend(move |(x, y)| {
                PathElement::new(
                    vec![(x, y), (x + 20 * s as i32, y)],
                    color.stroke_width(2 * s),
                )
            });
    }
    if let Some(last) = samples.last() {
        let instants = 7;
        for i in 0..instants {
            let t = last.t_s * i as f64 / (instants - 1) as f64;
            let at = samples
                .iter()
                .min_by(|a, b| (a.t_s - t).abs().total_cmp(&(b.t_s - t).abs()))
                .unwrap_or(last);
            let mut poly: Vec<(f64, f64, f64)> = (0..n).map(|j| pts(at, j)).collect();
            poly.push(poly[0]);
            chart
                .draw_series(LineSeries::new(
                    poly.clone(),
                    BLACK.mix(0.6).stroke_width(s),
                ))
                .map_err(err)?;
            chart
                .draw_series(
                    poly[..n]
                        .iter()
                        .enumerate()
                        .map(|(j, p)| Circle::new(*p, 4 * s, COLORS[j % COLORS.len()].filled())),
                )
                .map_err(err)?;
        }
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 16.0 * k))
        .margin(10 * s)
        .legend_area_size(30 * s)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK.stroke_width(s))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_ends_and_spaces_the_rest() {
        let pts: Vec<(i32, i32)> = (0..=100).map(|i| (i, 0)).collect();
        let kept = thin(&pts, |p| *p, 10.0);
        assert_eq!(kept.first(), Some(&(0, 0)));
        assert_eq!(kept.last(), Some(&(100, 0)));
        assert_eq!(kept.len(), 11);
        assert!(kept.windows(2).all(|w| w[1].0 - w[0].0 == 10));
        assert_eq!(thin(&[(3, 3)], |p| *p, 10.0), vec![(3, 3)]);
        assert!(thin::<(i32, i32)>(&[], |p| *p, 10.0).is_empty());
    }

    #[test]
    fn box_downsampling_averages_blocks() {
        // 4 x 2 pixels, s = 2: a black and a white block side by side, then mixed.
        let mut rgb = vec![255u8; 3 * 8];
        for px in [0usize, 1, 4, 5] {
            rgb[3 * px..3 * px + 3].fill(0);
        }
        assert_eq!(
            box_downsample(&rgb, (4, 2), 2),
            vec![0, 0, 0, 255, 255, 255]
        );
        rgb[3 * 2..3 * 2 + 3].fill(0);
        assert_eq!(box_downsample(&rgb, (4, 2), 2)[3..], [191, 191, 191]);
    }
}
