//! `skylane drone`: one simulated drone as two processes (inference + controller) under
//! the supervisor of `skylane-fleet` (an inference that dies is restarted while the
//! controller holds its failsafe). Its flags and both command lines are
//! `skylane_fleet::drone_args`; `skylane bench drone` is in `skylane-bench`.

use anyhow::{bail, Context, Result};
use skylane_fleet::drone::DroneEnd;
pub use skylane_fleet::drone_args::DroneArgs;

/// Runs `skylane drone`.
pub fn run(a: DroneArgs) -> Result<()> {
    let exe = skylane_fleet::local::exe()?;
    let launch = skylane_fleet::drone_args::launch(&a, &exe)?;
    eprintln!("{}", launch.summary);
    let log = launch.log;
    let upload = launch.upload;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let run = rt.block_on(skylane_fleet::drone::fly(
        launch.inference,
        launch.controller,
        |i, c| {
            eprintln!(
                "drone: inference pid {}, controller pid {}, log {}",
                i.map_or("-".into(), |p| p.to_string()),
                c.map_or("-".into(), |p| p.to_string()),
                log.display()
            )
        },
    ))?;
    let restarts = if run.inference_restarts > 0 {
        format!(" (inference restarted {} time(s))", run.inference_restarts)
    } else {
        String::new()
    };
    match run.end {
        DroneEnd::Flown(st) if st.success() => {
            eprintln!("drone: flight done{restarts}, log {}", log.display());
            match upload {
                Some(net) => upload_after_landing(&log, &net),
                None => Ok(()),
            }
        }
        DroneEnd::Flown(st) => bail!("controller failed ({st}){restarts}"),
        DroneEnd::Interrupted { signal } => {
            eprintln!("drone: {signal}: both processes stopped{restarts}");
            Ok(())
        }
        DroneEnd::InferenceFailing { status } => bail!(
            "the inference cannot start: it exited ({status}) {} times in a row as it started (its error is above){restarts}; both processes stopped",
            skylane_fleet::defaults::INFERENCE_CRASH_LOOP
        ),
    }
}

/// Uploads the flight log of a flight that ended well (`--upload`, fleet.toml's
/// `upload_after_landing`); a failure says how to resume.
fn upload_after_landing(log: &std::path::Path, net: &skylane_zenoh::ZenohArgs) -> Result<()> {
    let opts = skylane_zenoh::upload::UploadOptions {
        flight_end_wait: skylane_zenoh::defaults::UPLOAD_FLIGHT_END_WAIT,
        ..Default::default()
    };
    let s = crate::cmd_flights::upload_log(log, None, None, &opts, net).with_context(|| {
        format!(
            "the flight is done but its log did not reach the ground (a re-run of `skylane flights upload --flight-log {}` resumes)",
            log.display()
        )
    })?;
    eprintln!(
        "drone: flight log uploaded ({} bytes, {} chunks sent, {} held already)",
        s.bytes, s.sent, s.held_before
    );
    Ok(())
}
