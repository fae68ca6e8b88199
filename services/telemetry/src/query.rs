//! What `skylane fleet report` asks of the flight history and how it prints it: time
//! bounds (`2026-12-01`, `2026-12-01T08:00:00Z`, or a duration back from now: `7d`, `12h`),
//! the trend per route, model version and day or week (flights, completion rate, MWMD,
//! MCTD p50/p90) with its PNG plot of MCTD over time per route, and the flights as CSV.

use crate::report::{FleetReport, FlightReport};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// Milliseconds in a day.
const DAY_MS: u64 = 86_400_000;
/// Size of the trend plot, pixels (the route plots' width, wider for time).
pub const TREND_PLOT_SIZE: (u32, u32) = (1200, 700);

/// Errors of the report's arguments and outputs.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    /// A time that does not parse.
    #[error("{flag} {value:?}: expected a date (2026-12-01), a UTC time (2026-12-01T08:00:00Z) or a duration back from now (7d, 12h, 30m, 2w)")]
    BadTime {
        /// The flag.
        flag: String,
        /// What was given.
        value: String,
    },
    /// The plot could not be drawn or written.
    #[error("trend plot {path}: {message}")]
    Plot {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// Days since 1970-01-01 of a civil date (proleptic Gregorian; H. Hinnant's algorithm).
pub fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = if y >= 0 { y } else { y - 399 } / 400;
    let yoe = y - era * 400;
    let m = m as i64;
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The civil date of a day since 1970-01-01.
pub fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = if z >= 0 { z } else { z - 146_096 } / 146_097;
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

/// `2026-12-01` of a time, ms since the Unix epoch.
pub fn date_of(ms: u64) -> String {
    let (y, m, d) = civil_from_days((ms / DAY_MS) as i64);
    format!("{y:04}-{m:02}-{d:02}")
}

/// Parses a time bound: a date (its midnight UTC), a UTC time `YYYY-MM-DDTHH:MM[:SS][Z]`,
/// or a duration back from `now_ms` (`7d`, `12h`, `30m`, `45s`, `2w`).
pub fn parse_time(flag: &str, v: &str, now_ms: u64) -> Result<u64, QueryError> {
    let bad = || QueryError::BadTime {
        flag: flag.to_string(),
        value: v.to_string(),
    };
    let t = v.trim();
    if let Some(unit) = t.chars().last().filter(|c| c.is_ascii_alphabetic()) {
        if let Ok(n) = t[..t.len() - 1].parse::<u64>() {
            let ms = match unit {
                's' => 1_000,
                'm' => 60_000,
                'h' => 3_600_000,
                'd' => DAY_MS,
                'w' => 7 * DAY_MS,
                _ => return Err(bad()),
            };
            return Ok(now_ms.saturating_sub(n.saturating_mul(ms)));
        }
    }
    let (date, time) = match t.split_once(['T', ' ']) {
        Some((d, tm)) => (d, Some(tm.trim_end_matches('Z'))),
        None => (t, None),
    };
    let mut parts = date.split('-');
    let (Some(y), Some(m), Some(d), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(bad());
    };
    let (y, m, d): (i64, u32, u32) = (
        y.parse().map_err(|_| bad())?,
        m.parse().map_err(|_| bad())?,
        d.parse().map_err(|_| bad())?,
    );
    if !(1970..=9999).contains(&y) || !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return Err(bad());
    }
    let mut secs = 0u64;
    if let Some(tm) = time {
        let f: Vec<&str> = tm.split(':').collect();
        if !(2..=3).contains(&f.len()) {
            return Err(bad());
        }
        let n = |s: &str, max: u64| s.parse::<u64>().ok().filter(|v| *v < max).ok_or_else(bad);
        secs =
            n(f[0], 24)? * 3600 + n(f[1], 60)? * 60 + if f.len() == 3 { n(f[2], 61)? } else { 0 };
    }
    let days = days_from_civil(y, m, d);
    Ok(days.max(0) as u64 * DAY_MS + secs * 1000)
}

/// A trend's period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Period {
    /// Calendar days (UTC).
    Day,
    /// Weeks starting on Monday (UTC).
    Week,
}

impl Period {
    /// The start of the period holding `ms`, ms since the Unix epoch.
    pub fn start_of(self, ms: u64) -> u64 {
        let day = ms / DAY_MS;
        match self {
            Period::Day => day * DAY_MS,
            // 1970-01-01 was a Thursday: Monday is 3 days before it.
            Period::Week => ((day + 3) / 7 * 7).saturating_sub(3) * DAY_MS,
        }
    }
}

/// One row of the trend: a route and model version over one period.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrendRow {
    /// Route.
    pub route: String,
    /// Model version the flights count for (none: no single version).
    pub model_version: Option<u64>,
    /// The period's first day (`2026-12-01`).
    pub period: String,
    /// Its start, ms since the Unix epoch.
    pub period_start_unix_ms: u64,
    /// Ended flights.
    pub flights: usize,
    /// Of them completed.
    pub completed: usize,
    /// `completed / flights`.
    pub completion_rate: f64,
    /// Mean MWMD, metres.
    pub mean_mwmd_m: Option<f64>,
    /// Median MCTD, metres.
    pub mctd_p50_m: Option<f64>,
    /// 90th percentile of MCTD, metres.
    pub mctd_p90_m: Option<f64>,
}

fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let x = p.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (x - lo as f64))
}

/// The trend of the ended flights of `flights` (those with an end time: every row of the
/// `flights` table) per route, model version and period.
pub fn trend(flights: &[FlightReport], period: Period) -> Vec<TrendRow> {
    let mut by: BTreeMap<(String, Option<u64>, u64), Vec<&FlightReport>> = BTreeMap::new();
    for f in flights {
        // Every flight that ended (as the `flights` table holds them), whatever its outcome.
        let Some(end) = f.ended_unix_ms else { continue };
        let v = f.counted_model().map(|(v, _)| v);
        by.entry((f.route.clone(), v, period.start_of(end)))
            .or_default()
            .push(f);
    }
    by.into_iter()
        .map(|((route, model_version, start), fl)| {
            let completed = fl
                .iter()
                .filter(|f| f.outcome.as_deref() == Some("completed"))
                .count();
            let mut mctd: Vec<f64> = fl.iter().filter_map(|f| f.mctd_m).collect();
            mctd.sort_by(f64::total_cmp);
            let mwmd: Vec<f64> = fl.iter().filter_map(|f| f.mwmd_m).collect();
            TrendRow {
                route,
                model_version,
                period: date_of(start),
                period_start_unix_ms: start,
                flights: fl.len(),
                completed,
                completion_rate: completed as f64 / fl.len().max(1) as f64,
                mean_mwmd_m: (!mwmd.is_empty())
                    .then(|| mwmd.iter().sum::<f64>() / mwmd.len() as f64),
                mctd_p50_m: percentile(&mctd, 0.5),
                mctd_p90_m: percentile(&mctd, 0.9),
            }
        })
        .collect()
}

fn num(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.3}"))
}

fn version_text(v: Option<u64>) -> String {
    v.map_or("-".into(), |v| format!("v{v}"))
}

/// The trend as a text table, Markdown or CSV.
pub fn trend_table(rows: &[TrendRow], format: &str) -> String {
    let mut s = String::new();
    match format {
        "csv" => {
            let _ = writeln!(s, "route,model_version,period,flights,completed,completion_rate,mean_mwmd_m,mctd_p50_m,mctd_p90_m");
            for r in rows {
                let o = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
                let _ = writeln!(
                    s,
                    "{},{},{},{},{},{},{},{},{}",
                    csv_field(&r.route),
                    r.model_version.map_or(String::new(), |v| v.to_string()),
                    r.period,
                    r.flights,
                    r.completed,
                    r.completion_rate,
                    o(r.mean_mwmd_m),
                    o(r.mctd_p50_m),
                    o(r.mctd_p90_m)
                );
            }
        }
        "markdown" => {
            let _ = writeln!(s, "| route | model | period | flights | completion | MWMD m | MCTD p50 m | MCTD p90 m |");
            let _ = writeln!(s, "|---|---|---|---:|---:|---:|---:|---:|");
            for r in rows {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {:.0} % | {} | {} | {} |",
                    r.route,
                    version_text(r.model_version),
                    r.period,
                    r.flights,
                    r.completion_rate * 100.0,
                    num(r.mean_mwmd_m),
                    num(r.mctd_p50_m),
                    num(r.mctd_p90_m)
                );
            }
        }
        _ => {
            let _ = writeln!(
                s,
                "{:<16} {:<7} {:<10} {:>7} {:>10} {:>8} {:>10} {:>10}",
                "route",
                "model",
                "period",
                "flights",
                "completion",
                "MWMD m",
                "MCTD p50",
                "MCTD p90"
            );
            for r in rows {
                let _ = writeln!(
                    s,
                    "{:<16} {:<7} {:<10} {:>7} {:>9.0}% {:>8} {:>10} {:>10}",
                    r.route,
                    version_text(r.model_version),
                    r.period,
                    r.flights,
                    r.completion_rate * 100.0,
                    num(r.mean_mwmd_m),
                    num(r.mctd_p50_m),
                    num(r.mctd_p90_m)
                );
            }
        }
    }
    s
}

fn csv_field(v: &str) -> String {
    if v.contains([',', '"', '\n']) {
        format!("\"{}\"", v.replace('"', "\"\""))
    } else {
        v.to_string()
    }
}

/// Every flight of a report as CSV, one row each (the `flights` table's columns).
pub fn flights_csv(rep: &FleetReport) -> String {
    let mut s = String::from(
        "drone_id,flight_id,route,model_version,model_sha256,started_unix_ms,ended_unix_ms,outcome,drone_outcome,mwmd_m,mctd_m,xtd_m,max_cross_track_m,waypoints_passed,samples,missing,late,duplicates\n",
    );
    let o = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
    for f in &rep.flights {
        let m = f.counted_model();
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            csv_field(&f.drone_id),
            csv_field(&f.flight_id),
            csv_field(&f.route),
            m.map_or(String::new(), |(v, _)| v.to_string()),
            m.map_or(String::new(), |(_, s)| s.sha256.clone()),
            f.started_unix_ms.map_or(String::new(), |v| v.to_string()),
            f.ended_unix_ms.map_or(String::new(), |v| v.to_string()),
            f.outcome.as_deref().unwrap_or("in_progress"),
            f.drone_outcome.as_ref().map_or("", |c| c.outcome()),
            o(f.mwmd_m),
            o(f.mctd_m),
            o(f.xtd_m),
            o(f.max_cross_track_m),
            f.waypoints_passed.map_or(String::new(), |v| v.to_string()),
            f.samples,
            f.missing_count,
            f.late,
            f.duplicates
        );
    }
    s
}

/// Draws MCTD p50 over time, one line per route (its versions together: each point is a
/// period's route and version), to a PNG in the route plots' style.
pub fn plot_trend(rows: &[TrendRow], path: &Path) -> Result<(), QueryError> {
    let err = |m: String| QueryError::Plot {
        path: path.display().to_string(),
        message: m,
    };
    let pts: Vec<(&str, f64, f64)> = rows
        .iter()
        .filter_map(|r| {
            r.mctd_p50_m.map(|m| {
                (
                    r.route.as_str(),
                    r.period_start_unix_ms as f64 / DAY_MS as f64,
                    m,
                )
            })
        })
        .collect();
    let (x0, x1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let (x0, x1) = if pts.is_empty() {
        (0.0, 1.0)
    } else {
        (x0 - 0.5, x1 + 0.5)
    };
    let y1 = pts.iter().map(|p| p.2).fold(0.0f64, f64::max).max(0.1) * 1.15;
    let root = BitMapBackend::new(path, TREND_PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("MCTD p50 per route over time", ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, 0.0..y1)
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("day (UTC)")
        .y_desc("MCTD p50 (m)")
        .x_label_formatter(&|d| date_of((d.max(0.0) * DAY_MS as f64) as u64))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    let mut routes: Vec<&str> = pts.iter().map(|p| p.0).collect();
    routes.sort_unstable();
    routes.dedup();
    for (i, route) in routes.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let mut line: Vec<(f64, f64)> = pts
            .iter()
            .filter(|p| p.0 == *route)
            .map(|p| (p.1, p.2))
            .collect();
        line.sort_by(|a, b| a.0.total_cmp(&b.0));
        chart
            .draw_series(LineSeries::new(line.clone(), color.stroke_width(2)))
            .map_err(|e| err(e.to_string()))?
            .label(route.to_string())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        chart
            .draw_series(line.into_iter().map(|p| Circle::new(p, 4, color.filled())))
            .map_err(|e| err(e.to_string()))?;
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_and_durations_parse() {
        assert_eq!(days_from_civil(1970, 1, 1), 0);
        assert_eq!(
            civil_from_days(days_from_civil(2026, 12, 21)),
            (2026, 12, 21)
        );
        assert_eq!(
            date_of(parse_time("--since", "2026-03-01", 0).expect("date")),
            "2026-03-01"
        );
        assert_eq!(
            parse_time("--since", "2026-03-01T01:02:03Z", 0).expect("time")
                - parse_time("--since", "2026-03-01", 0).expect("date"),
            3_723_000
        );
        let now = 100 * DAY_MS;
        assert_eq!(parse_time("--since", "7d", now).expect("7d"), 93 * DAY_MS);
        assert_eq!(parse_time("--since", "2w", now).expect("2w"), 86 * DAY_MS);
        assert_eq!(
            parse_time("--since", "12h", now).expect("12h"),
            now - 12 * 3_600_000
        );
        for bad in ["7x", "yesterday", "2026-13-01", "2026-01-01T25:00", ""] {
            assert!(parse_time("--since", bad, now).is_err(), "{bad}");
        }
        // Weeks start on Monday: 2026-12-21 is one.
        let mon = days_from_civil(2026, 12, 21) as u64 * DAY_MS;
        assert_eq!(Period::Week.start_of(mon + 3 * DAY_MS), mon);
        assert_eq!(Period::Week.start_of(mon), mon);
    }
}
