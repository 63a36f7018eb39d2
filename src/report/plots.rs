//! The report's figures: panels of lines with shaded bands, drawn once by plotters into both an
//! SVG and a PNG (plotters' bitmap backend into a buffer, encoded by the `png` crate).
//!
//! No system font service is used: plotters' `ab_glyph` text path draws with a font registered
//! from bytes, Roboto (SIL Open Font License 1.1) from the `fontpkg-roboto` wheel that
//! `scripts/setup` fetches, pinned by version and SHA-256 in `scripts/deps.lock`, into `.deps/`
//! (`$MODERATE_DEPS_DIR` if set). It is read at run time, so `cargo build` does not need it; a
//! report made without it is an error that says to run `scripts/setup`. The SVGs name the
//! generic `sans-serif` family (the viewer's own font); the PNGs are drawn with Roboto.
//!
//! Not here: what is plotted (`mod.rs`).

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// Figure sizes in pixels.
pub const PANEL: (u32, u32) = (800, 520);

/// The font file inside the deps directory.
const FONT: &str = "fontpkg-roboto/fontpkg_roboto/files/Roboto[wdth,wght].ttf";

/// One line: its points (x, y, half-width of the band; 0 for none).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Series {
    pub label: String,
    /// Index into the palette (an algorithm's place in `Algo::ALL`).
    pub color: usize,
    pub points: Vec<(f64, f64, f64)>,
}

/// One chart of a figure.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// Registers the font with plotters once per process.
fn font() -> Result<()> {
    static REGISTERED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let path = envs::deps_dir().join(FONT);
            let bytes = std::fs::read(&path).map_err(|e| {
                format!(
                    "cannot read the report's font {}: {e}; run scripts/setup (it fetches fontpkg-roboto into .deps/)",
                    path.display()
                )
            })?;
            // plotters keeps fonts for the life of the process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, bytes)
                .map_err(|_| format!("{} is not a font plotters can read", path.display()))
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// A colour per algorithm (Tableau 10).
fn color(i: usize) -> RGBColor {
    const P: [u32; 10] =
        [0x1f77b4, 0xff7f0e, 0x2ca02c, 0xd62728, 0x9467bd, 0x8c564b, 0xe377c2, 0x7f7f7f, 0xbcbd22, 0x17becf];
    let [_, r, g, b] = P[i % P.len()].to_be_bytes();
    RGBColor(r, g, b)
}

/// A padded range covering `v` (0..1 when empty, widened when flat).
fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) =
        v.filter(|x| x.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 0.5 * lo.abs().max(1.0) };
    (lo - pad, hi + pad)
}

fn axis_number(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        let t = format!("{v:.2}");
        t.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing a figure: {e:?}")
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> Result<()> {
    let pts = || p.series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = range(pts().map(|q| q.0));
    let (y0, y1) = range(pts().flat_map(|q| [q.1 - q.2, q.1 + q.2]));
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 15))
        .x_label_formatter(&|v| axis_number(*v))
        .y_label_formatter(&|v| axis_number(*v))
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    if p.series.iter().all(|s| s.points.is_empty()) {
        let centre = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        chart
            .draw_series(std::iter::once(Text::new("no data", centre, ("sans-serif", 18).into_font())))
            .map_err(err)?;
        return Ok(());
    }
    for s in &p.series {
        let c = color(s.color);
        if s.points.iter().any(|q| q.2 > 0.0) {
            let upper = s.points.iter().map(|q| (q.0, q.1 + q.2));
            let lower = s.points.iter().rev().map(|q| (q.0, q.1 - q.2));
            let band = Polygon::new(upper.chain(lower).collect::<Vec<_>>(), c.mix(0.2).filled());
            chart.draw_series(std::iter::once(band)).map_err(err)?;
        }
        let drawn = if s.points.len() == 1 {
            chart.draw_series(s.points.iter().map(|q| Circle::new((q.0, q.1), 4, c.filled()))).map_err(err)?
        } else {
            chart.draw_series(LineSeries::new(s.points.iter().map(|q| (q.0, q.1)), c.stroke_width(2))).map_err(err)?
        };
        drawn.label(&s.label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
    }
    let (plot_w, plot_h) = chart.plotting_area().dim_in_pixel();
    let corner = legend_corner(&p.series, (x0, x1), (y0, y1), (plot_w as f64, plot_h as f64));
    chart
        .configure_series_labels()
        .position(corner.position().0)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.5))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)
}

/// A corner of the plotting area, where the legend goes.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Corner {
    LowerRight,
    UpperLeft,
    UpperRight,
    LowerLeft,
}

impl Corner {
    /// In the order of preference when corners tie: lower right first (rising learning curves
    /// leave it free, and it was the only place before the choice), then upper left.
    const ALL: [Corner; 4] = [Corner::LowerRight, Corner::UpperLeft, Corner::UpperRight, Corner::LowerLeft];

    /// plotters' position, and whether the corner is (right, upper).
    fn position(self) -> (SeriesLabelPosition, bool, bool) {
        match self {
            Corner::LowerRight => (SeriesLabelPosition::LowerRight, true, false),
            Corner::UpperLeft => (SeriesLabelPosition::UpperLeft, false, true),
            Corner::UpperRight => (SeriesLabelPosition::UpperRight, true, true),
            Corner::LowerLeft => (SeriesLabelPosition::LowerLeft, false, false),
        }
    }
}

/// The legend's size in pixels for these labels at the 13-pixel label font: plotters draws one
/// row per series (its text height plus a margin) after an 18-pixel line sample, inside a
/// margin. An estimate from the font size, generous rather than tight.
fn legend_size_px(series: &[Series]) -> (f64, f64) {
    let widest = series.iter().map(|s| s.label.chars().count()).max().unwrap_or(0) as f64;
    (40.0 + 7.5 * widest, 20.0 + 21.0 * series.len() as f64)
}

/// The corner whose legend box would hide the least of the data: like matplotlib's
/// `loc="best"`, the corner covering the fewest points sampled along each line and along the
/// edges of its band, so the curves' ends (what a reader looks at first) stay visible.
/// `plot_px` is the plotting area's size in pixels, to map the legend's box into data units.
fn legend_corner(series: &[Series], (x0, x1): (f64, f64), (y0, y1): (f64, f64), plot_px: (f64, f64)) -> Corner {
    // Points along every segment, so a line that crosses a corner counts even where it has no
    // vertex there; `(x, y)` in fractions of the plotting area, y up.
    const PER_SEGMENT: usize = 16;
    let fx = |x: f64| (x - x0) / (x1 - x0);
    let fy = |y: f64| (y - y0) / (y1 - y0);
    let mut samples: Vec<(f64, f64)> = vec![];
    for s in series {
        for offset in [0.0, 1.0, -1.0] {
            if offset != 0.0 && s.points.iter().all(|q| q.2 <= 0.0) {
                continue;
            }
            let curve: Vec<(f64, f64)> = s.points.iter().map(|q| (fx(q.0), fy(q.1 + offset * q.2))).collect();
            samples.extend(curve.first().copied());
            for w in curve.windows(2) {
                for i in 1..=PER_SEGMENT {
                    let t = i as f64 / PER_SEGMENT as f64;
                    samples.push((w[0].0 + t * (w[1].0 - w[0].0), w[0].1 + t * (w[1].1 - w[0].1)));
                }
            }
        }
    }
    let (lw, lh) = legend_size_px(series);
    let (bw, bh) = ((lw / plot_px.0).min(1.0), (lh / plot_px.1).min(1.0));
    let hidden = |c: Corner| {
        let (_, right, upper) = c.position();
        let (left, bottom) = (if right { 1.0 - bw } else { 0.0 }, if upper { 1.0 - bh } else { 0.0 });
        samples.iter().filter(|&&(x, y)| x >= left && x <= left + bw && y >= bottom && y <= bottom + bh).count()
    };
    // `min_by_key` keeps the first of equal corners, so ties go by `Corner::ALL`'s order.
    Corner::ALL.into_iter().min_by_key(|&c| hidden(c)).expect("four corners")
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, panels: &[Panel], cols: usize) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((panels.len().div_ceil(cols), cols));
    for (area, p) in areas.iter().zip(panels) {
        draw_panel(area, p)?;
    }
    root.present().map_err(err)
}

/// The pixel size of a figure of `panels` panels in `cols` columns.
pub fn size(panels: usize, cols: usize) -> (u32, u32) {
    let rows = panels.div_ceil(cols).max(1) as u32;
    (PANEL.0 * cols.min(panels.max(1)) as u32, PANEL.1 * rows)
}

/// Writes `stem.svg` and `stem.png`: the panels in a grid of `cols` columns.
pub fn figure(stem: &Path, panels: &[Panel], cols: usize) -> Result<()> {
    font()?;
    let cols = cols.clamp(1, panels.len().max(1));
    let (w, h) = size(panels.len(), cols);
    if let Some(dir) = stem.parent() {
        std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
    }
    let svg = stem.with_extension("svg");
    draw(SVGBackend::new(&svg, (w, h)).into_drawing_area(), panels, cols)
        .map_err(|e| anyhow!("{}: {e:#}", svg.display()))?;
    let mut pixels = vec![255u8; (w * h * 3) as usize];
    draw(BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area(), panels, cols)?;
    let png_path = stem.with_extension("png");
    let file = std::fs::File::create(&png_path).map_err(|e| anyhow!("cannot create {}: {e}", png_path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .and_then(|mut wr| {
            wr.write_image_data(&pixels)?;
            wr.finish()
        })
        .map_err(|e| anyhow!("writing {}: {e}", png_path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_padded_and_never_empty() {
        assert_eq!(range(std::iter::empty()), (0.0, 1.0));
        assert_eq!(range([0.0, 10.0].into_iter()), (-0.5, 10.5));
        let (lo, hi) = range([3.0, 3.0, f64::NAN].into_iter());
        assert!(lo < 3.0 && hi > 3.0);
        assert_eq!(axis_number(250_000.0), "250k");
        assert_eq!(
            (axis_number(-2.0), axis_number(-2.2), axis_number(0.25)),
            ("-2".into(), "-2.2".into(), "0.25".into())
        );
        assert_eq!(size(5, 3), (2400, 1040));
    }

    fn line(label: &str, points: &[(f64, f64)]) -> Series {
        Series { label: label.into(), color: 0, points: points.iter().map(|&(x, y)| (x, y, 0.0)).collect() }
    }

    #[test]
    fn the_legend_goes_to_the_corner_that_hides_the_least_data() {
        let (area, xs, ys) = ((700.0, 420.0), (0.0, 10.0), (0.0, 10.0));
        // Rising curves end in the upper right and leave the lower right free: the default.
        let rising = [line("a", &[(0.0, 0.0), (10.0, 10.0)]), line("b", &[(0.0, 1.0), (10.0, 9.0)])];
        assert_eq!(legend_corner(&rising, xs, ys, area), Corner::LowerRight);
        // Curves that finish low (a bias falling to 0, a loss) fill the lower right: the legend
        // moves to the upper right, which they have left.
        let falling = [line("a", &[(0.0, 10.0), (3.0, 1.0), (10.0, 0.5)]), line("b", &[(0.0, 9.0), (10.0, 0.0)])];
        assert_eq!(legend_corner(&falling, xs, ys, area), Corner::UpperRight);
        // A line that only crosses the lower-right box between two far vertices still counts.
        let crossing = [line("a", &[(0.0, 10.0), (10.0, 0.0)]), line("b", &[(0.0, 10.0), (10.0, 10.0)])];
        assert_eq!(legend_corner(&crossing, xs, ys, area), Corner::LowerLeft);
        // A band counts by its edges: one that widens to the whole height at the right end
        // fills both right corners, so the legend goes left.
        let band =
            Series { label: "a".into(), color: 0, points: vec![(0.0, 5.0, 0.5), (5.0, 5.0, 0.5), (10.0, 5.0, 5.0)] };
        let legend = legend_corner(&[band], xs, ys, area);
        assert!(matches!(legend, Corner::UpperLeft | Corner::LowerLeft), "{legend:?}");
    }
}
