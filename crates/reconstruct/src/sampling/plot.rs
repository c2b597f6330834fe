//! Fig. 11's plots of the parametric eigenspace ([`super::eigenspace`]), each as PNG and
//! SVG:
//!
//! * `retained_variability.{png,svg}` (Fig. 11(a)): the cumulative retained variability
//!   Σ_{j≤i} σ_j / Σ σ_j against the component i, one line per (database, channel),
//!   coloured by light character (halogen blue, diffuse red, as in the paper; other lights
//!   take the next colours of a fixed list), with a legend per light.
//! * `eigenspace.{png,svg}` (Fig. 11(b, c)): every image as v_iᵀΣ, in three panels
//!   (components 1–2, 1–3, 2–3), coloured by channel (R, G, B) with a marker per database.
//!
//! Text is drawn with DejaVu Sans, embedded (`assets/fonts/`, licence beside it), so that
//! neither format needs a system font, fontconfig or freetype. The PNG is encoded by
//! reflectd-core's writer.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::element::DynElement;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};
use reflectd_core::store::{png_io, write_atomic};

use super::eigenspace::{DatabaseEigenspace, EigenspaceError};

/// File stems (each written as `.png` and `.svg`).
pub const RETAINED_VARIABILITY: &str = "retained_variability";
pub const EIGENSPACE: &str = "eigenspace";

const RETAINED_SIZE: (u32, u32) = (960, 640);
const EIGENSPACE_SIZE: (u32, u32) = (1500, 560);
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-subset.ttf");
/// Lights other than halogen and diffuse, in order of first appearance.
const OTHER_LIGHTS: [RGBColor; 5] = [
    RGBColor(0, 150, 60),
    RGBColor(230, 130, 0),
    RGBColor(140, 60, 170),
    RGBColor(120, 80, 40),
    RGBColor(0, 160, 170),
];
const CHANNEL_COLOURS: [RGBColor; 3] = [RED, GREEN, BLUE];

#[derive(Clone, Copy)]
enum Plot {
    Retained,
    Eigenspace,
}

/// Write both plots, as PNG and SVG, into `dir`; returns the four paths.
pub fn write_plots(
    spaces: &[DatabaseEigenspace],
    dir: &Path,
) -> Result<Vec<PathBuf>, EigenspaceError> {
    if spaces.is_empty() {
        return Err(EigenspaceError::NoDatabases);
    }
    let mut written = Vec::with_capacity(4);
    for (plot, stem, size) in [
        (Plot::Retained, RETAINED_VARIABILITY, RETAINED_SIZE),
        (Plot::Eigenspace, EIGENSPACE, EIGENSPACE_SIZE),
    ] {
        let png = dir.join(format!("{stem}.png"));
        write_png(plot, spaces, size, &png)?;
        written.push(png);
        let svg = dir.join(format!("{stem}.svg"));
        write_svg(plot, spaces, size, &svg)?;
        written.push(svg);
    }
    Ok(written)
}

/// The pixel size a file written by [`write_plots`] has, from its stem.
pub fn size_of(path: &Path) -> Option<(u32, u32)> {
    match path.file_stem()?.to_str()? {
        RETAINED_VARIABILITY => Some(RETAINED_SIZE),
        EIGENSPACE => Some(EIGENSPACE_SIZE),
        _ => None,
    }
}

fn write_png(
    plot: Plot,
    spaces: &[DatabaseEigenspace],
    (w, h): (u32, u32),
    path: &Path,
) -> Result<(), EigenspaceError> {
    register_embedded_font(path)?;
    let mut pixels = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        draw(plot, &root, spaces).map_err(|e| plot_error(path, e))?;
    }
    png_io::write(path, w, h, 3, &pixels)?;
    Ok(())
}

fn write_svg(
    plot: Plot,
    spaces: &[DatabaseEigenspace],
    size: (u32, u32),
    path: &Path,
) -> Result<(), EigenspaceError> {
    register_embedded_font(path)?;
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
        draw(plot, &root, spaces).map_err(|e| plot_error(path, e))?;
    }
    write_atomic(path, text.as_bytes())?;
    Ok(())
}

fn plot_error(path: &Path, error: impl std::fmt::Display) -> EigenspaceError {
    EigenspaceError::Plot {
        path: path.to_owned(),
        message: error.to_string(),
    }
}

/// Plotters' `ab_glyph` text looks fonts up by family; register ours once as sans-serif.
fn register_embedded_font(path: &Path) -> Result<(), EigenspaceError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(plot_error(path, "the embedded font does not parse"))
    }
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

fn draw<DB: DrawingBackend>(
    plot: Plot,
    root: &DrawingArea<DB, Shift>,
    spaces: &[DatabaseEigenspace],
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    match plot {
        Plot::Retained => draw_retained(root, spaces)?,
        Plot::Eigenspace => draw_eigenspace(root, spaces)?,
    }
    root.present()
}

/// Halogen blue and diffuse red (the paper's), any other light the next fixed colour.
fn light_colour(spaces: &[DatabaseEigenspace], light: &str) -> RGBColor {
    match light.to_ascii_lowercase().as_str() {
        "halogen" => BLUE,
        "diffuse" => RED,
        _ => {
            let mut others: Vec<&str> = Vec::new();
            for s in spaces {
                let l = s.light.to_ascii_lowercase();
                if l != "halogen" && l != "diffuse" && !others.contains(&s.light.as_str()) {
                    others.push(&s.light);
                }
            }
            let at = others.iter().position(|l| *l == light).unwrap_or(0);
            OTHER_LIGHTS[at % OTHER_LIGHTS.len()]
        }
    }
}

fn draw_retained<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    spaces: &[DatabaseEigenspace],
) -> DrawResult<DB> {
    let components = spaces
        .iter()
        .map(|s| s.channels[0].sigma.len())
        .max()
        .unwrap_or(1)
        .max(2);
    let mut chart = ChartBuilder::on(root)
        .caption("Retained variability (Fig. 11a)", ("sans-serif", 26))
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(1f64..components as f64, 0f64..1.02)?;
    chart
        .configure_mesh()
        .x_labels(components.min(20))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .x_desc("component i")
        .y_desc("cumulative retained variability Σσ (fraction of total)")
        .axis_desc_style(("sans-serif", 18))
        .draw()?;
    let mut labelled: Vec<&str> = Vec::new();
    for space in spaces {
        let colour = light_colour(spaces, &space.light);
        for channel in &space.channels {
            let points = (channel.cumulative.iter().enumerate()).map(|(i, c)| ((i + 1) as f64, *c));
            let series = chart.draw_series(LineSeries::new(points, colour.stroke_width(2)))?;
            if !labelled.contains(&space.light.as_str()) {
                labelled.push(&space.light);
                series.label(space.light.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
                });
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 18))
        .draw()
}

fn draw_eigenspace<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    spaces: &[DatabaseEigenspace],
) -> DrawResult<DB> {
    let root = root.titled(
        "Images in the parametric eigenspace, v_i^T Σ (Fig. 11b); colour: channel, marker: database",
        ("sans-serif", 22),
    )?;
    let panels = root.split_evenly((1, 3));
    for (panel, (a, b)) in panels.iter().zip([(0, 1), (0, 2), (1, 2)]) {
        let mut chart = ChartBuilder::on(panel)
            .margin(14)
            .x_label_area_size(46)
            .y_label_area_size(70)
            .build_cartesian_2d(axis_range(spaces, a), axis_range(spaces, b))?;
        chart
            .configure_mesh()
            .x_desc(format!("component {}", a + 1))
            .y_desc(format!("component {}", b + 1))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        let first_panel = (a, b) == (0, 1);
        for (d, space) in spaces.iter().enumerate() {
            for (c, (channel, colour)) in space.channels.iter().zip(CHANNEL_COLOURS).enumerate() {
                let points = channel.projections.iter().map(|p| (p[a], p[b]));
                let series = chart.draw_series(points.map(|at| marker(d, at, colour.filled())))?;
                // One legend entry per database, on its R series, drawn in black.
                if first_panel && c == 0 {
                    series
                        .label(space.name.as_str())
                        .legend(move |at| marker(d, at, BLACK.filled()));
                }
            }
        }
        if first_panel {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 15))
                .draw()?;
        }
    }
    Ok(())
}

/// Database `index`'s marker: a filled circle, triangle, cross, ring or hollow triangle,
/// in turn.
fn marker<DB: DrawingBackend, C: Clone + 'static>(
    index: usize,
    at: C,
    style: ShapeStyle,
) -> DynElement<'static, DB, C> {
    let outline = style.color.stroke_width(2);
    match index % 5 {
        0 => Circle::new(at, 4, style).into_dyn(),
        1 => TriangleMarker::new(at, 5, style).into_dyn(),
        2 => Cross::new(at, 4, outline).into_dyn(),
        3 => Circle::new(at, 4, outline).into_dyn(),
        _ => TriangleMarker::new(at, 5, outline).into_dyn(),
    }
}

/// The span of coordinate `axis` over every finite point, padded 8%; -1..1 if there is
/// none.
fn axis_range(spaces: &[DatabaseEigenspace], axis: usize) -> std::ops::Range<f64> {
    let values = spaces
        .iter()
        .flat_map(|s| s.channels.iter())
        .flat_map(|c| c.projections.iter().map(move |p| p[axis]))
        .filter(|v| v.is_finite());
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if lo > hi {
        return -1.0..1.0;
    }
    let pad = ((hi - lo) * 0.08)
        .max(1e-9 * hi.abs().max(lo.abs()))
        .max(1e-12);
    lo - pad..hi + pad
}
