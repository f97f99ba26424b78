//! What the tools read of this host and its processes from `/proc`: a
//! process's CPU time and memory, the load average and the CPU model, for
//! the figures of `emloc bench`, `emloc loadtest` and its `--mesh` mode.
//! Each reads 0 (or "unknown") where `/proc` has nothing to say.

/// CPU time (user + system, every thread) of process `pid`, s (0 when
/// unreadable).
pub fn proc_cpu_s(pid: u32) -> f64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // the fields after the command name, which is in parentheses
    let rest = text.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    // utime and stime are fields 14 and 15 of stat(5), 11 and 12 here
    // SAFETY: sysconf takes a plain integer and has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    let hz = if hz > 0 { hz as f64 } else { 100.0 };
    (ticks(11) + ticks(12)) as f64 / hz
}

/// `VmRSS` and `VmHWM` of process `pid`, kB (0 when unreadable).
pub fn proc_status_kb(pid: u32) -> (u64, u64) {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// The 1-minute load average (0 when unreadable).
pub fn loadavg_1m() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse().ok())
        .unwrap_or(0.0)
}

/// The CPU's model name from `/proc/cpuinfo` ("unknown" when unreadable):
/// every performance figure names the CPU it ran on.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::*;

    #[test]
    fn proc_cpu_reads_this_process() {
        let t0 = proc_cpu_s(std::process::id());
        let mut x = 0u64;
        let start = Instant::now();
        while start.elapsed() < Duration::from_millis(50) {
            x = std::hint::black_box(x.wrapping_add(1));
        }
        assert!(proc_cpu_s(std::process::id()) > t0, "{x}");
        assert_eq!(proc_cpu_s(u32::MAX), 0.0);
    }

    #[test]
    fn proc_status_reads_this_process() {
        let (rss, hwm) = proc_status_kb(std::process::id());
        assert!(rss > 0 && hwm >= rss, "{rss} {hwm}");
        assert_eq!(proc_status_kb(u32::MAX), (0, 0));
    }

    #[test]
    fn cpu_model_names_something() {
        assert!(!cpu_model().is_empty());
    }
}
