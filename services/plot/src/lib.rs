//! The one route plotter of skylane (the paper's Fig. 3 style): a route's waypoints in red
//! and flown paths over them, on equal scales, as a PNG.
//!
//! Data flow: the caller (closed-loop evaluation in `skylane-eval`, the fleet report in
//! `skylane-telemetry`) turns its flights into [`Series`] of east/north points, metres, and
//! calls [`plot_route`]; nothing here knows a route file, a flight log or a report.

use plotters::prelude::*;
use std::path::{Path, PathBuf};

pub use plotters::style::RGBColor;

/// Drawing a plot failed (the file, what failed).
#[derive(Debug, thiserror::Error)]
#[error("plot {path}: {message}")]
pub struct PlotError {
    /// The PNG being written.
    pub path: PathBuf,
    /// What failed.
    pub message: String,
}

/// One legend entry: paths drawn in one colour.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Each path's (east, north) points, metres.
    pub paths: Vec<Vec<(f64, f64)>>,
    /// Colour.
    pub color: RGBColor,
}

/// What [`plot_route`] draws.
#[derive(Debug, Clone, PartialEq)]
pub struct RoutePlot<'a> {
    /// Caption.
    pub title: &'a str,
    /// The route's waypoints (east, north), metres; may be empty (the route is not known).
    pub waypoints: &'a [(f64, f64)],
    /// The paths, first series drawn on top.
    pub series: &'a [Series],
    /// Image size, pixels.
    pub size: (u32, u32),
}

/// The region shown: centre and half extents, equal metres per pixel on both axes, with a
/// margin; non-finite points are left out and nothing at all shows a small square.
fn extent(points: impl Iterator<Item = (f64, f64)>, size: (u32, u32)) -> ((f64, f64), f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    let aspect = f64::from(size.0) / f64::from(size.1.max(1));
    let half_h = ((y1 - y0) / 2.0).max((x1 - x0) / 2.0 / aspect) * 1.1 + 2.0;
    (((x0 + x1) / 2.0, (y0 + y1) / 2.0), half_h * aspect, half_h)
}

/// Draws `plot` into the PNG `path`: every series' paths (a legend entry per series), then
/// the waypoints joined by a light line.
pub fn plot_route(path: &Path, plot: &RoutePlot<'_>) -> Result<(), PlotError> {
    let err = |e: String| PlotError {
        path: path.to_path_buf(),
        message: e,
    };
    let all = plot.waypoints.iter().copied().chain(
        plot.series
            .iter()
            .flat_map(|s| s.paths.iter().flatten().copied()),
    );
    let ((cx, cy), half_w, half_h) = extent(all, plot.size);
    let root = BitMapBackend::new(path, plot.size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(plot.title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d((cx - half_w)..(cx + half_w), (cy - half_h)..(cy + half_h))
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("x east (m)")
        .y_desc("y north (m)")
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    // Last series first, so the first one lies on top.
    for s in plot.series.iter().rev() {
        let color = s.color;
        for (i, p) in s.paths.iter().enumerate() {
            let line = chart
                .draw_series(LineSeries::new(p.iter().copied(), color.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?;
            if i == 0 {
                line.label(s.label.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
        }
    }
    if !plot.waypoints.is_empty() {
        chart
            .draw_series(LineSeries::new(
                plot.waypoints.iter().copied(),
                RED.mix(0.35).stroke_width(1),
            ))
            .map_err(|e| err(e.to_string()))?;
        chart
            .draw_series(
                plot.waypoints
                    .iter()
                    .map(|&p| Circle::new(p, 5, RED.filled())),
            )
            .map_err(|e| err(e.to_string()))?
            .label("waypoints")
            .legend(|(x, y)| Circle::new((x + 10, y), 5, RED.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_extent_holds_every_finite_point_at_equal_scales() {
        let pts = [(0.0, 0.0), (100.0, 10.0), (f64::NAN, 1e9), (50.0, -5.0)];
        let ((cx, cy), hw, hh) = extent(pts.into_iter(), (800, 400));
        assert!((cx - 50.0).abs() < 1e-9 && (cy - 2.5).abs() < 1e-9);
        assert!(cx - hw <= 0.0 && cx + hw >= 100.0 && cy - hh <= -5.0 && cy + hh >= 10.0);
        assert!((hw / hh - 2.0).abs() < 1e-9, "equal metres per pixel");
        let (c, _, h) = extent(std::iter::empty(), (100, 100));
        assert_eq!(c, (0.0, 0.0));
        assert!(h > 1.0);
    }

    #[test]
    fn a_plot_is_a_png_of_the_asked_size_with_the_paths_drawn() {
        let dir = tempfile::tempdir().expect("tempdir");
        let png = dir.path().join("route.png");
        let series = [Series {
            label: "flown".into(),
            paths: vec![vec![(0.0, 0.0), (40.0, 3.0), (80.0, 0.0)]],
            color: RGBColor(0, 0, 255),
        }];
        plot_route(
            &png,
            &RoutePlot {
                title: "a route",
                waypoints: &[(0.0, 0.0), (80.0, 0.0)],
                series: &series,
                size: (320, 200),
            },
        )
        .expect("plot");
        let bytes = std::fs::read(&png).expect("read");
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        // IHDR: width and height, big-endian, at bytes 16..24.
        assert_eq!(
            u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]),
            320
        );
        assert_eq!(
            u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]),
            200
        );
    }

    #[test]
    fn an_unwritable_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().expect("tempdir");
        let png = dir.path().join("no-such-folder").join("route.png");
        let e = plot_route(
            &png,
            &RoutePlot {
                title: "t",
                waypoints: &[],
                series: &[],
                size: (64, 64),
            },
        )
        .expect_err("no folder");
        assert!(e.to_string().contains("no-such-folder"), "{e}");
    }
}
