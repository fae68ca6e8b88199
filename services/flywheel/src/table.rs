//! The flywheel as the command line prints it: one table row per iteration as it ends,
//! then the oracle and each iteration's time.

use crate::iterate::{FlywheelRecord, IterationRecord};

/// A length in metres with two decimals, or `-` when there is none.
fn metres(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.2}"))
}

/// The table's header line.
pub fn header() -> String {
    format!(
        "{:>4} {:>11} {:>9} {:>9} {:>12} {:>12} {:>7} {:>8}  model",
        "iter", "completed", "MWMD m", "MCTD m", "MCTD-oracle", "MWMD-oracle", "frames", "time s"
    )
}

impl IterationRecord {
    /// The iteration's row under [`header`].
    pub fn table_row(&self) -> String {
        let e = &self.evaluation;
        format!(
            "{:>4} {:>11} {:>9} {:>9} {:>12.2} {:>12.2} {:>7} {:>8.1}  {}",
            self.iteration,
            format!("{}/{}", e.model.completed, e.model.runs),
            metres(e.model.mwmd_all_m),
            metres(e.model.mctd_all_m),
            e.mctd_to_oracle_m,
            e.mwmd_to_oracle_m,
            self.retraining.as_ref().map_or(0, |t| t.dataset_frames),
            self.total_s,
            self.model_sha256
        )
    }
}

impl FlywheelRecord {
    /// The oracle's figures: `on the same starts: C/N completed, MCTD M m`.
    pub fn oracle_words(&self) -> String {
        let o = &self.oracle;
        format!(
            "on the same starts: {}/{} completed, MCTD {}",
            o.completed,
            o.runs,
            o.mctd_all_m
                .map_or("-".to_string(), |v| format!("{v:.2} m"))
        )
    }

    /// The lines after the table: the oracle on the same starts, each retraining
    /// iteration's time by stage.
    pub fn closing_lines(&self) -> Vec<String> {
        let mut out = vec![format!("oracle {}", self.oracle_words())];
        out.extend(self.iterations.iter().skip(1).map(|r| {
            format!(
                "iteration {}: fly {:.1} s, label {:.1} s, retrain {:.1} s, evaluate {:.1} s, total {:.1} s",
                r.iteration, r.fly_s, r.label_s, r.retrain_s, r.eval_s, r.total_s
            )
        }));
        out
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_header_names_every_column_once() {
        let h = super::header();
        for c in [
            "iter",
            "completed",
            "MWMD m",
            "MCTD m",
            "MCTD-oracle",
            "frames",
            "model",
        ] {
            assert_eq!(h.matches(c).count(), 1, "{c} in {h}");
        }
        assert_eq!(super::metres(None), "-");
        assert_eq!(super::metres(Some(0.456)), "0.46");
    }
}
