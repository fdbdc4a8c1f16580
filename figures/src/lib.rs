//! PNG figures with plotters: stacked time-series panels sharing one x axis, and (for the
//! jitter histograms) a log-count bar chart. The font is embedded, so no system font is
//! needed.

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Context};
use plotters::prelude::*;
pub use plotters::style::RGBColor;

pub const BLUE: RGBColor = RGBColor(31, 119, 180);
pub const RED: RGBColor = RGBColor(214, 39, 40);
pub const GREEN: RGBColor = RGBColor(44, 160, 44);
pub const ORANGE: RGBColor = RGBColor(255, 127, 14);

/// Largest number of points drawn per series; longer series are decimated by stride.
const MAX_POINTS: usize = 4000;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // The bytes are a valid TrueType font shipped by the crate; failure would only
        // leave the figures without text, which the PNG itself would show.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT);
    });
}

pub struct Series {
    pub label: String,
    pub color: RGBColor,
    pub points: Vec<(f64, f64)>,
}

pub struct Panel {
    pub y_label: String,
    pub series: Vec<Series>,
}

fn bounds(panel: &Panel) -> (f64, f64, f64, f64) {
    let mut b = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in panel.series.iter().flat_map(|s| s.points.iter()).filter(|(x, y)| x.is_finite() && y.is_finite()) {
        b = (b.0.min(*x), b.1.max(*x), b.2.min(*y), b.3.max(*y));
    }
    if !b.0.is_finite() {
        return (0.0, 1.0, -1.0, 1.0);
    }
    if b.1 <= b.0 {
        b.1 = b.0 + 1.0;
    }
    let pad = ((b.3 - b.2) * 0.05).max(1e-12);
    (b.0, b.1, b.2 - pad, b.3 + pad)
}

/// Draws the panels one above the other into a PNG at `path`.
pub fn time_panels(path: &Path, title: &str, x_label: &str, panels: &[Panel]) -> anyhow::Result<()> {
    time_panels_marked(path, title, x_label, panels, &[])
}

/// As [`time_panels`], with vertical markers (x, label) drawn across every panel.
pub fn time_panels_marked(
    path: &Path,
    title: &str,
    x_label: &str,
    panels: &[Panel],
    markers: &[(f64, String)],
) -> anyhow::Result<()> {
    register_font();
    let height = 60 + 300 * panels.len() as u32;
    let root = BitMapBackend::new(path, (1000, height)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error + '_>> {
        root.fill(&WHITE)?;
        let (head, body) = root.split_vertically(50);
        head.titled(title, ("sans-serif", 26))?;
        let areas = body.split_evenly((panels.len(), 1));
        for (area, panel) in areas.iter().zip(panels) {
            let (x0, x1, y0, y1) = bounds(panel);
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(90)
                .build_cartesian_2d(x0..x1, y0..y1)?;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(panel.y_label.as_str())
                .y_label_formatter(&|v| format!("{v:.3e}"))
                .label_style(("sans-serif", 15))
                .draw()?;
            for series in &panel.series {
                let stride = series.points.len().div_ceil(MAX_POINTS).max(1);
                let color = series.color;
                chart
                    .draw_series(LineSeries::new(
                        series.points.iter().step_by(stride).copied().filter(|(x, y)| x.is_finite() && y.is_finite()),
                        color.stroke_width(2),
                    ))?
                    .label(series.label.as_str())
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(3)));
            }
            for (x, label) in markers {
                chart.draw_series(std::iter::once(PathElement::new(
                    [(*x, y0), (*x, y1)],
                    BLACK.mix(0.6).stroke_width(2),
                )))?;
                chart.draw_series(std::iter::once(Text::new(label.clone(), (*x, y1), ("sans-serif", 15))))?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 16))
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow!("{e}")).with_context(|| format!("drawing {}", path.display()))
}

/// A histogram with a log-scaled count axis: `bins` are (lower edge, upper edge, count);
/// `marker` (x, label) draws a vertical line, such as the deadline.
pub fn log_histogram(
    path: &Path,
    title: &str,
    x_label: &str,
    bins: &[(f64, f64, u64)],
    marker: Option<(f64, &str)>,
) -> anyhow::Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error + '_>> {
        root.fill(&WHITE)?;
        let x0 = bins.iter().map(|b| b.0).fold(f64::INFINITY, f64::min).min(0.0);
        let x1 = bins.iter().map(|b| b.1).fold(f64::NEG_INFINITY, f64::max).max(x0 + 1.0);
        let x1 = marker.map_or(x1, |(x, _)| x1.max(x * 1.05));
        let top = bins.iter().map(|b| b.2).max().unwrap_or(1).max(1) as f64 * 2.0;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, (0.5f64..top).log_scale())?;
        chart.configure_mesh().x_desc(x_label).y_desc("count (log)").label_style(("sans-serif", 15)).draw()?;
        chart.draw_series(
            bins.iter()
                .filter(|b| b.2 > 0)
                .map(|&(lo, hi, n)| Rectangle::new([(lo, 0.5), (hi, n as f64)], BLUE.filled())),
        )?;
        if let Some((x, label)) = marker {
            chart.draw_series(std::iter::once(PathElement::new([(x, 0.5), (x, top)], RED.stroke_width(2))))?;
            chart.draw_series(std::iter::once(Text::new(label.to_owned(), (x, top / 2.0), ("sans-serif", 16))))?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow!("{e}")).with_context(|| format!("drawing {}", path.display()))
}
