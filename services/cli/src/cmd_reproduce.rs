//! `skylane reproduce`: the paper's experiment end to end (`skylane_eval::reproduce`); its
//! flags and the settings they ask for are `skylane_eval::reproduce::args`.

use anyhow::{Context, Result};
use skylane_core::default_routes_dir;
pub use skylane_eval::reproduce::args::ReproduceArgs;
use skylane_eval::reproduce::args::{command_line, settings};
use skylane_eval::reproduce::{self, Work};

/// Runs `skylane reproduce`.
pub fn run(a: ReproduceArgs) -> Result<()> {
    let records = a
        .records
        .clone()
        .unwrap_or_else(|| reproduce::records_beside(&a.results));
    let work = Work::new(&a.work, &records);
    if a.page_only {
        reproduce::page::write(&work, &a.results).with_context(|| {
            format!("writing {} from {}", a.results.display(), records.display())
        })?;
        println!("wrote {}", a.results.display());
        return Ok(());
    }
    let s = settings(&a)?;
    let sum = reproduce::run(
        &s,
        &command_line(&a),
        &work,
        &default_routes_dir(),
        &a.results,
    )?;
    let i = &sum.invocation;
    println!(
        "{}: collected {} dataset(s), trained {} model(s), flew {} evaluation(s) in {:.0} min; wrote {}",
        sum.key,
        i.collected,
        i.trained,
        i.flown,
        i.wall_s / 60.0,
        sum.page.display()
    );
    Ok(())
}
