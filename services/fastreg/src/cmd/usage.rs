//! CPU time and peak resident memory of the fleet's processes, read from `/proc` (Linux; elsewhere
//! nothing is measured). A process restarted by the supervisor counts under its name with every pid
//! it had.

use std::collections::BTreeMap;
use std::time::Instant;

/// One reading of one process.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reading {
    /// User + system CPU time so far (s).
    pub cpu_s: f64,
    /// Peak resident set (`VmHWM`, kB).
    pub peak_rss_kb: u64,
}

/// Reads `/proc/<pid>/stat` (utime, stime) and `/proc/<pid>/status` (`VmHWM`).
pub fn read(pid: u32) -> Option<Reading> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // the command name is in parentheses and may hold spaces: fields count from after the last ')'
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // fields 14 and 15 of stat(5), the 12th and 13th after the name
    let (utime, stime): (u64, u64) = (f.get(11)?.parse().ok()?, f.get(12)?.parse().ok()?);
    // SAFETY: sysconf reads a constant of the running system.
    let tick = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let peak_rss_kb = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())?;
    Some(Reading { cpu_s: (utime + stime) as f64 / tick, peak_rss_kb })
}

/// The processes' usage over a run, sampled as it goes.
#[derive(Debug)]
pub struct Usage {
    started: Instant,
    /// name → pid → its last reading
    last: BTreeMap<String, BTreeMap<u32, Reading>>,
}

impl Usage {
    pub fn new() -> Self {
        Self { started: Instant::now(), last: BTreeMap::new() }
    }

    /// Samples a running process.
    pub fn sample(&mut self, name: &str, pid: u32) {
        if let Some(r) = read(pid) {
            self.last.entry(name.to_string()).or_default().insert(pid, r);
        }
    }

    /// One row per process: CPU as a share of one core over the run, and peak RSS.
    pub fn table(&self) -> String {
        let wall = self.started.elapsed().as_secs_f64().max(1e-9);
        let mut s = format!("{:<10} {:>12} {:>10} {:>14}\n", "process", "CPU s", "CPU %", "peak RSS MB");
        for (name, pids) in &self.last {
            let cpu: f64 = pids.values().map(|r| r.cpu_s).sum();
            let rss = pids.values().map(|r| r.peak_rss_kb).max().unwrap_or(0) as f64 / 1024.0;
            s += &format!("{name:<10} {cpu:>12.1} {:>10.0} {rss:>14.1}\n", 100.0 * cpu / wall);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// This process: some CPU time, a resident set of at least a megabyte; a pid that does not
    /// exist reads as nothing.
    #[test]
    fn reads_this_process() {
        let mut v = 0u64;
        for i in 0..2_000_000u64 {
            v = v.wrapping_add(std::hint::black_box(i));
        }
        std::hint::black_box(v);
        let r = read(std::process::id()).expect("/proc of this process");
        assert!(r.cpu_s >= 0.0 && r.peak_rss_kb > 1024, "{r:?}");
        assert!(read(u32::MAX).is_none());
        let mut u = Usage::new();
        u.sample("self", std::process::id());
        let t = u.table();
        assert!(t.lines().nth(1).is_some_and(|l| l.starts_with("self")), "{t}");
    }
}
