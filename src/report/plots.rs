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
    const P: [(u8, u8, u8); 10] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    let (r, g, b) = P[i % P.len()];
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
        chart
            .draw_series(std::iter::once(Text::new(
                "no data",
                ((x0 + x1) / 2.0, (y0 + y1) / 2.0),
                ("sans-serif", 18).into_font(),
            )))
            .map_err(err)?;
        return Ok(());
    }
    for s in &p.series {
        let c = color(s.color);
        if s.points.iter().any(|q| q.2 > 0.0) {
            let upper = s.points.iter().map(|q| (q.0, q.1 + q.2));
            let lower = s.points.iter().rev().map(|q| (q.0, q.1 - q.2));
            chart
                .draw_series(std::iter::once(Polygon::new(upper.chain(lower).collect::<Vec<_>>(), c.mix(0.2).filled())))
                .map_err(err)?;
        }
        let line = s.points.iter().map(|q| (q.0, q.1));
        let drawn = if s.points.len() == 1 {
            chart.draw_series(s.points.iter().map(|q| Circle::new((q.0, q.1), 4, c.filled()))).map_err(err)?
        } else {
            chart.draw_series(LineSeries::new(line, c.stroke_width(2))).map_err(err)?
        };
        drawn.label(&s.label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.5))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)?;
    Ok(())
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, panels: &[Panel], cols: usize) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let rows = panels.len().div_ceil(cols);
    let areas = root.split_evenly((rows, cols));
    for (area, p) in areas.iter().zip(panels) {
        draw_panel(area, p)?;
    }
    root.present().map_err(err)?;
    Ok(())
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
        .map_err(|e| anyhow!("writing {}: {e}", png_path.display()))?;
    Ok(())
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
}
