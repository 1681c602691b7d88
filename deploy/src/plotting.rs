//! The plot scaffolding shared by the report's figures (`corra demo`, `corra plot`:
//! `crate::report::plots`) and the experiment's (`corra experiment`:
//! `crate::experiment::plots`): the font lookup, one drawing routine written into both an
//! SVG and a PNG file, and the legend pieces both use.
//!
//! Text needs a TrueType font file, looked up at run time (Debian: `fonts-dejavu-core`);
//! without one the plots are drawn without any text (the callers say so).

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Font files tried in order (Debian/Ubuntu, Fedora, Arch, Liberation, FreeFont).
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
];

/// Registers the first font found as plotters' "sans-serif"; returns its path, or None
/// when no font file exists (plots are then drawn without text).
pub fn font() -> Option<&'static Path> {
    static FONT: OnceLock<Option<PathBuf>> = OnceLock::new();
    FONT.get_or_init(|| {
        for p in FONT_PATHS {
            let Ok(bytes) = std::fs::read(p) else {
                continue;
            };
            // plotters keeps a &'static font: the bytes live as long as the process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return Some(PathBuf::from(p));
            }
        }
        None
    })
    .as_deref()
}

/// What a drawing routine returns: plotters' errors differ by backend, so they are kept
/// as their debug text.
pub type DResult = std::result::Result<(), String>;

/// A plotters error as text (for `map_err`).
pub fn e<T: std::fmt::Debug>(err: T) -> String {
    format!("{err:?}")
}

/// A drawing routine usable with any backend (plotters' closures cannot be generic, so
/// the routines are structs with a generic method).
pub trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult;
}

/// Fills a figure white and, when `title` is given, writes it across the top (28 px);
/// returns the area to draw in (below the title).
pub fn page<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: Option<&str>,
) -> std::result::Result<DrawingArea<DB, Shift>, String> {
    root.fill(&WHITE).map_err(e)?;
    match title {
        Some(t) => root.titled(t, ("sans-serif", 28)).map_err(e),
        None => Ok(root.clone()),
    }
}

/// Writes `<stem>.svg` and `<stem>.png` into `dir` with the same drawing routine; returns
/// both paths (SVG first).
pub fn write_figure<F: Figure>(
    dir: &Path,
    stem: &str,
    size: (u32, u32),
    fig: &F,
) -> Result<Vec<PathBuf>> {
    let svg = dir.join(format!("{stem}.svg"));
    let png = dir.join(format!("{stem}.png"));
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        fig.draw(&root)
            .map_err(|m| anyhow!("drawing {}: {m}", svg.display()))?;
        root.present()
            .map_err(|m| anyhow!("writing {}: {m:?}", svg.display()))?;
    }
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        fig.draw(&root)
            .map_err(|m| anyhow!("drawing {}: {m}", png.display()))?;
        root.present()
            .map_err(|m| anyhow!("writing {}: {m:?}", png.display()))?;
    }
    Ok(vec![svg, png])
}

/// The legend mark of a line series: a 20-pixel line in its colour and width.
pub fn line_mark(color: RGBColor, width: u32) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(width))
}

/// A chart with two f64 axes, as every plot here has.
pub type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws the legend of the labelled series at `position`: white, mostly opaque
/// background (`opacity`), black border, and the label font size if given.
pub fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    position: SeriesLabelPosition,
    opacity: f64,
    font_size: Option<u32>,
) -> DResult {
    let mut labels = chart.configure_series_labels();
    labels
        .position(position)
        .background_style(WHITE.mix(opacity))
        .border_style(BLACK);
    if let Some(size) = font_size {
        labels.label_font(("sans-serif", size));
    }
    labels.draw().map_err(e)
}
