//! Fig.-3 style plots: the route's true waypoints in red, the positions the drone reached
//! in blue (and, lighter, the baselines' flights).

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

/// Draws waypoints and flights to a PNG of `size` pixels.
pub fn plot_flights(
    path: &Path,
    title: &str,
    waypoints: &[Point2<f64>],
    series: &[Series<'_>],
    size: (u32, u32),
) -> Result<(), EvalError> {
    let err = |e: String| EvalError::Plot {
        path: path.to_path_buf(),
        message: e,
    };
    let mut lo = Point2::new(f64::INFINITY, f64::INFINITY);
    let mut hi = Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
    let all = waypoints
        .iter()
        .chain(series.iter().flat_map(|s| s.flights.iter().flatten()));
    for p in all {
        lo = Point2::new(lo.x.min(p.x), lo.y.min(p.y));
        hi = Point2::new(hi.x.max(p.x), hi.y.max(p.y));
    }
    // Equal scales on both axes, with a margin.
    let c = nalgebra::center(&lo, &hi);
    let aspect = f64::from(size.0) / f64::from(size.1);
    let half_h = ((hi.y - lo.y) / 2.0).max((hi.x - lo.x) / 2.0 / aspect) * 1.1 + 2.0;
    let half_w = half_h * aspect;
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(
            (c.x - half_w)..(c.x + half_w),
            (c.y - half_h)..(c.y + half_h),
        )
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("x east (m)")
        .y_desc("y north (m)")
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    for s in series.iter().rev() {
        let color = s.color;
        for (i, f) in s.flights.iter().enumerate() {
            let line = chart
                .draw_series(LineSeries::new(
                    f.iter().map(|p| (p.x, p.y)),
                    color.stroke_width(2),
                ))
                .map_err(|e| err(e.to_string()))?;
            if i == 0 {
                line.label(s.label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
        }
    }
    chart
        .draw_series(LineSeries::new(
            waypoints.iter().map(|p| (p.x, p.y)),
            RED.mix(0.35).stroke_width(1),
        ))
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(
            waypoints
                .iter()
                .map(|p| Circle::new((p.x, p.y), 5, RED.filled())),
        )
        .map_err(|e| err(e.to_string()))?
        .label("waypoints")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, RED.filled()));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}
