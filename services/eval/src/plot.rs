//! Fig.-3 style plots: the route's true waypoints in red, the positions the drone reached
//! in blue (and, lighter, the baselines' flights), drawn by the one route plotter
//! (`skylane-plot`); and the box plots of the results page.

use crate::EvalError;
use nalgebra::Point2;
use plotters::prelude::*;
use std::path::Path;

/// One set of flights to draw.
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// Each flight's positions.
    pub flights: &'a [Vec<Point2<f64>>],
    /// Colour.
    pub color: RGBColor,
}

/// Draws waypoints and flights to a PNG of `size` pixels ([`skylane_plot::plot_route`],
/// the first series on top).
pub fn plot_flights(
    path: &Path,
    title: &str,
    waypoints: &[Point2<f64>],
    series: &[Series<'_>],
    size: (u32, u32),
) -> Result<(), EvalError> {
    let xy = |p: &Point2<f64>| (p.x, p.y);
    let series: Vec<skylane_plot::Series> = series
        .iter()
        .map(|s| skylane_plot::Series {
            label: s.label.to_string(),
            paths: s
                .flights
                .iter()
                .map(|f| f.iter().map(xy).collect())
                .collect(),
            color: s.color,
        })
        .collect();
    let waypoints: Vec<(f64, f64)> = waypoints.iter().map(xy).collect();
    skylane_plot::plot_route(
        path,
        &skylane_plot::RoutePlot {
            title,
            waypoints: &waypoints,
            series: &series,
            size,
        },
    )
    .map_err(|e| EvalError::Plot {
        path: e.path,
        message: e.message,
    })
}

/// One box of a box plot: a label and its values.
pub struct BoxGroup<'a> {
    /// Label under the box.
    pub label: &'a str,
    /// The values (one per flight).
    pub values: &'a [f64],
}

/// One panel of a box plot: a title and its boxes.
pub struct BoxPanel<'a> {
    /// Panel title (and y axis).
    pub title: &'a str,
    /// Boxes, left to right.
    pub groups: Vec<BoxGroup<'a>>,
}

/// Box plots side by side, one panel each: per box the quartiles (box), the median (line),
/// the extremes (whiskers) and every value as a dot, so a handful of flights stays
/// readable. Non-finite values are left out.
pub fn box_plot(
    path: &Path,
    title: &str,
    panels: &[BoxPanel<'_>],
    size: (u32, u32),
) -> Result<(), EvalError> {
    let err = |e: String| EvalError::Plot {
        path: path.to_path_buf(),
        message: e,
    };
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let root = root
        .titled(title, ("sans-serif", 20))
        .map_err(|e| err(e.to_string()))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (panel, area) in panels.iter().zip(areas) {
        let finite: Vec<Vec<f64>> = panel
            .groups
            .iter()
            .map(|g| g.values.iter().copied().filter(|v| v.is_finite()).collect())
            .collect();
        let top = finite
            .iter()
            .flatten()
            .fold(0.0f64, |m, v| m.max(*v))
            .max(0.1)
            * 1.15;
        let n = panel.groups.len().max(1);
        let labels: Vec<String> = panel.groups.iter().map(|g| g.label.to_string()).collect();
        let mut chart = ChartBuilder::on(&area)
            .caption(panel.title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(45)
            .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0.0f64..top)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_labels(n)
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    labels.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc("metres")
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (i, v) in finite.iter().enumerate() {
            let x = i as f64;
            let q = |p| crate::stats::quantile(v, p);
            if let (Some(lo), Some(q1), Some(med), Some(q3), Some(hi)) =
                (q(0.0), q(0.25), q(0.5), q(0.75), q(1.0))
            {
                let w = 0.25;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x - w, q1), (x + w, q3)],
                        BLUE.mix(0.15).filled(),
                    )))
                    .map_err(|e| err(e.to_string()))?;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x - w, q1), (x + w, q3)],
                        BLUE.stroke_width(1),
                    )))
                    .map_err(|e| err(e.to_string()))?;
                for line in [
                    vec![(x - w, med), (x + w, med)],
                    vec![(x, q3), (x, hi)],
                    vec![(x, q1), (x, lo)],
                    vec![(x - w / 2.0, hi), (x + w / 2.0, hi)],
                    vec![(x - w / 2.0, lo), (x + w / 2.0, lo)],
                ] {
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            line,
                            BLUE.stroke_width(2),
                        )))
                        .map_err(|e| err(e.to_string()))?;
                }
            }
            let k = v.len().max(1) as f64;
            chart
                .draw_series(v.iter().enumerate().map(|(j, y)| {
                    // Spread the dots across the box so equal values stay visible.
                    let dx = (j as f64 + 0.5) / k * 0.4 - 0.2;
                    Circle::new((x + dx, *y), 3, BLACK.filled())
                }))
                .map_err(|e| err(e.to_string()))?;
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}
