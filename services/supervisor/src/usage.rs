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
    /// Resident set now (`VmRSS`, kB).
    pub rss_kb: u64,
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
    let kb = |key: &str| -> Option<u64> {
        status.lines().find_map(|l| l.strip_prefix(key)).and_then(|v| v.split_whitespace().next())?.parse().ok()
    };
    Some(Reading { cpu_s: (utime + stime) as f64 / tick, peak_rss_kb: kb("VmHWM:")?, rss_kb: kb("VmRSS:")? })
}

/// The processes' usage over a run, sampled as it goes.
#[derive(Debug)]
pub struct Usage {
    started: Instant,
    /// Seconds after the start at which the warm resident set is read.
    warm_up_s: f64,
    /// name → pid → its last reading
    last: BTreeMap<String, BTreeMap<u32, Reading>>,
    /// name → resident set (kB) at the first sample after the warm-up, and at the last sample
    rss: BTreeMap<String, (Option<u64>, u64)>,
    /// The last sample's time: the end of the run the CPU shares are over.
    last_sample: Instant,
}

impl Usage {
    pub fn new(warm_up_s: f64) -> Self {
        let now = Instant::now();
        Self { started: now, warm_up_s, last: BTreeMap::new(), rss: BTreeMap::new(), last_sample: now }
    }

    /// Samples a running process.
    pub fn sample(&mut self, name: &str, pid: u32) {
        if let Some(r) = read(pid) {
            self.last_sample = Instant::now();
            self.last.entry(name.to_string()).or_default().insert(pid, r);
            let warm = self.started.elapsed().as_secs_f64() >= self.warm_up_s;
            let e = self.rss.entry(name.to_string()).or_insert((None, 0));
            if warm && e.0.is_none() {
                e.0 = Some(r.rss_kb);
            }
            e.1 = r.rss_kb;
        }
    }

    /// Resident set (MB) after the warm-up and at the end, per process.
    pub fn rss_mb(&self) -> BTreeMap<String, (Option<f64>, f64)> {
        self.rss.iter().map(|(n, (w, e))| (n.clone(), (w.map(|w| w as f64 / 1024.0), *e as f64 / 1024.0))).collect()
    }

    /// One row per process: CPU as a share of one core over the run, and peak RSS.
    pub fn table(&self) -> String {
        let wall = (self.last_sample - self.started).as_secs_f64().max(1e-9);
        let mut s = format!(
            "{:<10} {:>10} {:>8} {:>14} {:>14} {:>12}\n",
            "process",
            "CPU s",
            "CPU %",
            format!("RSS {:.0} s MB", self.warm_up_s),
            "RSS end MB",
            "peak RSS MB"
        );
        let rss = self.rss_mb();
        for (name, pids) in &self.last {
            let cpu: f64 = pids.values().map(|r| r.cpu_s).sum();
            let peak = pids.values().map(|r| r.peak_rss_kb).max().unwrap_or(0) as f64 / 1024.0;
            let (warm, end) = rss.get(name).copied().unwrap_or((None, 0.0));
            let warm = warm.map_or("-".to_string(), |w| format!("{w:.1}"));
            s += &format!("{name:<10} {cpu:>10.1} {:>8.0} {warm:>14} {end:>14.1} {peak:>12.1}\n", 100.0 * cpu / wall);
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
        let mut u = Usage::new(0.0);
        u.sample("self", std::process::id());
        assert!(u.rss_mb().get("self").is_some_and(|(w, e)| w.is_some_and(|w| w > 1.0) && *e > 1.0));
        let t = u.table();
        assert!(t.lines().nth(1).is_some_and(|l| l.starts_with("self")), "{t}");
    }
}
