//! The one way skylane starts a headless Chromium (the live view's benchmark and the
//! dashboard's browser tests): a fresh profile folder, `--headless --no-sandbox
//! --disable-gpu`, and every background connection and throttling off, so that a closed
//! machine's page runs at full rate and reaches nothing but the page it is given.

use std::path::Path;
use std::process::{Command, Stdio};

/// The flags every headless Chromium of skylane runs with.
pub const HEADLESS_FLAGS: [&str; 11] = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
];

/// A headless Chromium `bin` with its profile in `profile` and a window of `width` x
/// `height` CSS pixels; its standard input and output closed (the caller adds its own
/// flags, the page and what it does with standard error, then spawns it).
pub fn headless_chromium(bin: &Path, profile: &Path, width: u32, height: u32) -> Command {
    let mut c = Command::new(bin);
    c.args(HEADLESS_FLAGS)
        .arg(format!("--window-size={width},{height}"))
        .arg(format!("--user-data-dir={}", profile.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    c
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_command_names_its_profile_and_size() {
        let c = super::headless_chromium(
            std::path::Path::new("chromium"),
            std::path::Path::new("/tmp/p"),
            800,
            600,
        );
        let args: Vec<String> = c
            .get_args()
            .map(|a| a.to_string_lossy().into_owned())
            .collect();
        assert_eq!(&args[..super::HEADLESS_FLAGS.len()], super::HEADLESS_FLAGS);
        assert!(args.contains(&"--window-size=800,600".to_string()));
        assert!(args.contains(&"--user-data-dir=/tmp/p".to_string()));
    }
}
