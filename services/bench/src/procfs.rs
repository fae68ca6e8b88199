//! The `/proc` readers every benchmark uses: CPU time of a process, this process's resident
//! and peak memory, and the machine's load averages (Linux).

/// Linux's `USER_HZ`, the unit of the CPU times in `/proc/<pid>/stat`.
const CLOCK_TICKS_PER_S: f64 = 100.0;

/// CPU time (user + system, all threads) of process `pid`, or of this process with `None`,
/// in seconds, from `/proc/<pid>/stat`.
pub fn cpu_seconds(pid: Option<u32>) -> Option<f64> {
    let file = match pid {
        Some(p) => format!("/proc/{p}/stat"),
        None => "/proc/self/stat".to_string(),
    };
    let s = std::fs::read_to_string(file).ok()?;
    let (_, rest) = s.rsplit_once(')')?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the command: state is field 0, utime 11 and stime 12, in clock ticks.
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / CLOCK_TICKS_PER_S)
}

/// A `kB` field of `/proc/self/status` (`VmRSS`, `VmHWM`, ...).
fn status_kb(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Resident memory of this process, kB (0 when `/proc` cannot tell).
pub fn rss_kb() -> u64 {
    status_kb("VmRSS").unwrap_or(0)
}

/// Peak resident memory of this process, MB.
pub fn peak_rss_mb() -> Option<f64> {
    status_kb("VmHWM").map(|kb| kb as f64 / 1024.0)
}

/// The machine's load averages (1, 5, 15 minutes), as `/proc/loadavg` gives them.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|| "unknown".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_has_cpu_time_and_memory() {
        // Burn a little CPU so the counter is past zero ticks on any machine.
        let mut x = 0u64;
        let t = std::time::Instant::now();
        while t.elapsed() < std::time::Duration::from_millis(30) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        assert!(cpu_seconds(None).is_some());
        assert!(cpu_seconds(Some(std::process::id())).is_some());
        assert!(rss_kb() > 0);
        assert!(peak_rss_mb().is_some_and(|m| m * 1024.0 >= rss_kb() as f64 * 0.5));
        assert_eq!(cpu_seconds(Some(u32::MAX)), None);
    }
}
