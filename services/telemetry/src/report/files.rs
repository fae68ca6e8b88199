//! The report's files: `report.json`, `report.md` and one PNG per route with every flown
//! path over its waypoints.

use super::{FleetReport, FlightReport, PLOT_SIZE};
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
/// shades, one legend entry per flight) into `path`, with the one route plotter
/// ([`skylane_plot::plot_route`]).
pub fn plot_route(
    path: &Path,
    route_name: &str,
    route: Option<&Route>,
    flights: &[&FlightReport],
) -> Result<(), ReportError> {
    let series: Vec<skylane_plot::Series> = flights
        .iter()
        .enumerate()
        .map(|(i, f)| skylane_plot::Series {
            label: format!("{} {}", f.drone_id, f.flight_id),
            paths: vec![f.path.iter().map(|p| (p[0], p[1])).collect()],
            color: skylane_plot::RGBColor(
                0,
                (60 + (i * 47) % 150) as u8,
                255 - ((i * 31) % 120) as u8,
            ),
        })
        .collect();
    let waypoints: Vec<(f64, f64)> = route
        .map(|r| r.waypoints.iter().map(|p| (p.x, p.y)).collect())
        .unwrap_or_default();
    skylane_plot::plot_route(
        path,
        &skylane_plot::RoutePlot {
            title: &format!("route {route_name}: {} flight(s)", flights.len()),
            waypoints: &waypoints,
            series: &series,
            size: PLOT_SIZE,
        },
    )
    .map_err(|e| ReportError::Plot {
        path: e.path,
        message: e.message,
    })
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
