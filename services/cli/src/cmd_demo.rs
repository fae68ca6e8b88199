//! `skylane demo`: the whole system on built-in defaults, in a few minutes on a laptop's CPU
//! (crate `skylane-demo`: the flights, or with `--rollout` the canary rollout).

use anyhow::Result;

/// Runs `skylane demo`.
pub fn run(a: skylane_demo::Settings) -> Result<()> {
    skylane_demo::run(&a, &skylane_demo::Stderr)
}
