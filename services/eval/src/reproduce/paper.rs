//! The paper's published figures (Amer et al., Tables 1 and 2), the bar the results page
//! compares with.

/// Table 1: route, environment, training images, length (m), SAC (rad).
pub const TABLE1: &[(&str, &str, u32, f64, f64)] = &[
    ("blocks-1", "Blocks", 6824, 145.90, 5.00),
    ("blocks-2", "Blocks", 19490, 239.39, 4.48),
    ("landscape-3", "Landscape", 20993, 267.22, 4.23),
    ("landscape-4", "Landscape", 32364, 412.16, 6.63),
];

/// Table 2: (route, random start) → [MWMD FCNN, GRU-2, GRU-4, MCTD FCNN, GRU-2, GRU-4],
/// metres; `None` where the paper has no figure (its GRU-4 drifted away on path 4).
pub const TABLE2: &[(&str, bool, [Option<f64>; 6])] = &[
    (
        "blocks-1",
        false,
        [
            Some(0.92),
            Some(1.2),
            Some(0.94),
            Some(1.62),
            Some(0.93),
            Some(0.92),
        ],
    ),
    (
        "blocks-1",
        true,
        [
            Some(0.92),
            Some(1.25),
            Some(1.01),
            Some(1.64),
            Some(0.97),
            Some(0.96),
        ],
    ),
    (
        "blocks-2",
        false,
        [
            Some(1.12),
            Some(1.57),
            Some(2.51),
            Some(1.55),
            Some(2.63),
            Some(3.90),
        ],
    ),
    (
        "blocks-2",
        true,
        [
            Some(1.16),
            Some(1.64),
            Some(2.86),
            Some(1.53),
            Some(2.66),
            Some(4.34),
        ],
    ),
    (
        "landscape-3",
        false,
        [
            Some(0.86),
            Some(2.62),
            Some(2.77),
            Some(1.07),
            Some(2.85),
            Some(3.44),
        ],
    ),
    (
        "landscape-3",
        true,
        [
            Some(0.87),
            Some(2.62),
            Some(2.01),
            Some(1.41),
            Some(2.89),
            Some(3.56),
        ],
    ),
    (
        "landscape-4",
        false,
        [Some(0.82), Some(1.28), None, Some(1.05), Some(1.65), None],
    ),
    (
        "landscape-4",
        true,
        [Some(0.83), Some(1.29), None, Some(1.1), Some(1.73), None],
    ),
];

/// Table 2's "Average" rows exactly as the paper prints them (random start →
/// [MWMD FCNN, GRU-2, GRU-4, MCTD FCNN, GRU-2, GRU-4]), kept as text so that the page shows
/// them digit for digit (the paper rounds unevenly: 0.945, 1.7, 1.9). They are not always
/// the mean of its own per-route figures (GRU-2 nominal MCTD: 2.01 printed, 2.02 recomputed).
pub const TABLE2_AVERAGES: &[(bool, [&str; 6])] = &[
    (false, ["0.93", "1.67", "2.07", "1.32", "2.01", "2.75"]),
    (true, ["0.945", "1.7", "1.9", "1.42", "2.06", "2.95"]),
];

/// The paper's printed averages (MWMD, MCTD) for a start and head, as printed.
pub fn table2_average(random_start: bool, head: &str) -> Option<(&'static str, &'static str)> {
    let col = match head {
        "fcnn" => 0,
        "gru2" => 1,
        "gru4" => 2,
        _ => return None,
    };
    TABLE2_AVERAGES
        .iter()
        .find(|t| t.0 == random_start)
        .map(|t| (t.1[col], t.1[col + 3]))
}

/// The paper's (MWMD, MCTD) for a route, start and head (`fcnn`, `gru2`, `gru4`).
pub fn table2(route: &str, random_start: bool, head: &str) -> (Option<f64>, Option<f64>) {
    let col = match head {
        "fcnn" => 0,
        "gru2" => 1,
        "gru4" => 2,
        _ => return (None, None),
    };
    TABLE2
        .iter()
        .find(|t| t.0 == route && t.1 == random_start)
        .map_or((None, None), |t| (t.2[col], t.2[col + 3]))
}

/// The paper's Table 1 row of a route.
pub fn table1(route: &str) -> Option<&'static (&'static str, &'static str, u32, f64, f64)> {
    TABLE1.iter().find(|t| t.0 == route)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The printed averages are transcribed as printed: each is near the mean of the
    /// paper's own per-route figures (the paper rounds, and its GRU-4 random MWMD, 1.9, is
    /// 0.06 below the mean 1.96 of its three routes), and the lookup finds each column.
    #[test]
    fn printed_averages_are_near_the_papers_own_means() {
        let routes = ["blocks-1", "blocks-2", "landscape-3", "landscape-4"];
        for random in [false, true] {
            for head in ["fcnn", "gru2", "gru4"] {
                let (m, c) = table2_average(random, head).expect("a printed average");
                let mean = |i: usize| {
                    let v: Vec<f64> = routes
                        .iter()
                        .filter_map(|r| {
                            let t = table2(r, random, head);
                            if i == 0 {
                                t.0
                            } else {
                                t.1
                            }
                        })
                        .collect();
                    v.iter().sum::<f64>() / v.len() as f64
                };
                let pm: f64 = m.parse().expect("a number");
                let pc: f64 = c.parse().expect("a number");
                assert!(
                    (pm - mean(0)).abs() < 0.07,
                    "{head} {random}: MWMD {m} vs {}",
                    mean(0)
                );
                assert!(
                    (pc - mean(1)).abs() < 0.07,
                    "{head} {random}: MCTD {c} vs {}",
                    mean(1)
                );
            }
        }
        assert_eq!(table2_average(true, "gru4"), Some(("1.9", "2.95")));
        assert_eq!(table2_average(false, "other"), None);
    }
}
