//! The report's files: `report.json`, `report.md` and one PNG per route with every flown
//! path over its waypoints.

use super::{FleetReport, FlightReport, PLOT_SIZE};
use plotters::prelude::*;
use skylane_core::Route;
use std::path::{Path, PathBuf};

/// Errors writing report files.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A file could not be written.
    #[error("write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Drawing failed.
    #[error("plot {path}: {message}")]
    Plot {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// Serialising failed.
    #[error("json: {0}")]
    Json(String),
}

/// Files written by [`write_report`].
#[derive(Debug, Clone, PartialEq)]
pub struct WrittenReport {
    /// report.json
    pub json: PathBuf,
    /// report.md
    pub markdown: PathBuf,
    /// (route, png) per route.
    pub plots: Vec<(String, PathBuf)>,
}

/// Draws every flown path of `route_name` over its waypoints (waypoints red, paths blue
/// shades) into `path`.
pub fn plot_route(
    path: &Path,
    route_name: &str,
    route: Option<&Route>,
    flights: &[&FlightReport],
) -> Result<(), ReportError> {
    let perr = |m: String| ReportError::Plot {
        path: path.to_path_buf(),
        message: m,
    };
    let mut xs: Vec<f64> = Vec::new();
    let mut ys: Vec<f64> = Vec::new();
    if let Some(r) = route {
        xs.extend(r.waypoints.iter().map(|w| w.x));
        ys.extend(r.waypoints.iter().map(|w| w.y));
    }
    for f in flights {
        xs.extend(f.path.iter().map(|p| p[0]));
        ys.extend(f.path.iter().map(|p| p[1]));
    }
    let lo = |v: &[f64]| {
        v.iter()
            .copied()
            .filter(|x| x.is_finite())
            .fold(f64::INFINITY, f64::min)
    };
    let hi = |v: &[f64]| {
        v.iter()
            .copied()
            .filter(|x| x.is_finite())
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let (mut x0, mut x1, mut y0, mut y1) = (lo(&xs), hi(&xs), lo(&ys), hi(&ys));
    if !(x0.is_finite() && y0.is_finite()) {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    // Equal scale on both axes, with a margin.
    let span = (x1 - x0).max(y1 - y0).max(1.0) * 1.1;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (x0, x1, y0, y1) = (
        cx - span / 2.0,
        cx + span / 2.0,
        cy - span / 2.0,
        cy + span / 2.0,
    );
    let root = BitMapBackend::new(path, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("route {route_name}: {} flight(s)", flights.len()),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| perr(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("x east (m)")
        .y_desc("y north (m)")
        .draw()
        .map_err(|e| perr(e.to_string()))?;
    for (i, f) in flights.iter().enumerate() {
        let shade = RGBColor(0, (60 + (i * 47) % 150) as u8, 255 - ((i * 31) % 120) as u8);
        let pts: Vec<(f64, f64)> = f.path.iter().map(|p| (p[0], p[1])).collect();
        chart
            .draw_series(LineSeries::new(pts, shade.stroke_width(2)))
            .map_err(|e| perr(e.to_string()))?
            .label(format!("{} {}", f.drone_id, f.flight_id))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], shade.stroke_width(2))
            });
    }
    if let Some(r) = route {
        let w: Vec<(f64, f64)> = r.waypoints.iter().map(|p| (p.x, p.y)).collect();
        chart
            .draw_series(LineSeries::new(w.clone(), RED.stroke_width(1)))
            .map_err(|e| perr(e.to_string()))?;
        chart
            .draw_series(w.into_iter().map(|p| Circle::new(p, 5, RED.filled())))
            .map_err(|e| perr(e.to_string()))?
            .label("waypoints")
            .legend(|(x, y)| Circle::new((x + 10, y), 5, RED.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| perr(e.to_string()))?;
    root.present().map_err(|e| perr(e.to_string()))?;
    Ok(())
}

/// Writes `report.json`, `report.md` and `<route>.png` per route into `out_dir`; route
/// files are looked up in `routes_dir` (a route not found is plotted without waypoints).
pub fn write_report(
    report: &FleetReport,
    out_dir: &Path,
    routes_dir: &Path,
) -> Result<WrittenReport, ReportError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReportError::Io { path, source }
    };
    std::fs::create_dir_all(out_dir).map_err(io(out_dir))?;
    let mut plots = Vec::new();
    for r in &report.routes {
        let route = Route::resolve(&r.route, routes_dir).ok();
        let flights: Vec<&FlightReport> = report
            .flights
            .iter()
            .filter(|f| f.route == r.route)
            .collect();
        let p = out_dir.join(format!("{}.png", r.route));
        plot_route(&p, &r.route, route.as_ref(), &flights)?;
        plots.push((r.route.clone(), p));
    }
    let json = out_dir.join("report.json");
    let text =
        serde_json::to_string_pretty(report).map_err(|e| ReportError::Json(e.to_string()))?;
    std::fs::write(&json, text).map_err(io(&json))?;
    let markdown = out_dir.join("report.md");
    std::fs::write(&markdown, report.to_markdown(&plots)).map_err(io(&markdown))?;
    Ok(WrittenReport {
        json,
        markdown,
        plots,
    })
}
