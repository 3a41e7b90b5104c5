//! `fastreg stats`: live latency of a running fleet — p50 / p95 / p99 / max per stage and per agent,
//! end to end from sensor time — from the stage stamps the messages carry; optionally a Chrome /
//! Perfetto trace (`chrome://tracing`, ui.perfetto.dev) of every message seen.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastreg_messages::ipc;
use fastreg_messages::ipc::OrIpc;
use fastreg_messages::{STAGE_NAMES, STAGES, Stage};

use crate::cli::StatsArgs;
use fastreg_supervisor::score::latency_table;
use fastreg_supervisor::supervisor::{catch_signals, stop_requested};

/// Chrome trace events (`ph: "X"` complete events, µs) for one message's stamps: one span per
/// stage interval, on the process that did it, one thread per agent.
pub fn trace_events(out: &mut Vec<String>, agent: u32, label: &str, st: &[u64; STAGES], t0: u64) {
    const SPANS: [(Stage, Stage, u32); 7] = [
        (Stage::Sensor, Stage::Ingest, 1),
        (Stage::Ingest, Stage::EncoderIn, 2),
        (Stage::EncoderIn, Stage::EncoderOut, 2),
        (Stage::EncoderOut, Stage::MatcherIn, 3),
        (Stage::MatcherIn, Stage::MatcherOut, 3),
        (Stage::MatcherOut, Stage::FusionIn, 4),
        (Stage::FusionIn, Stage::FusionOut, 4),
    ];
    for (a, b, pid) in SPANS {
        let (sa, sb) = (st[a as usize], st[b as usize]);
        if sa == 0 || sb < sa || sa < t0 {
            continue;
        }
        let name = format!("{} → {}", STAGE_NAMES[a as usize], STAGE_NAMES[b as usize]);
        out.push(format!(
            r#"{{"name":"{name}","cat":"{label}","ph":"X","ts":{:.3},"dur":{:.3},"pid":{pid},"tid":{agent}}}"#,
            (sa - t0) as f64 / 1e3,
            (sb - sa) as f64 / 1e3
        ));
    }
}

fn per_agent(stamps: &BTreeMap<u32, Vec<f64>>) -> String {
    let mut s = format!("{:<8} {:>6} {:>8} {:>8} {:>8}\n", "agent", "pairs", "p50 ms", "p95 ms", "max ms");
    for (a, v) in stamps {
        let mut v = v.clone();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
        let _ = writeln!(s, "{a:<8} {:>6} {:>8.1} {:>8.1} {:>8.1}", v.len(), q(0.5), q(0.95), v[v.len() - 1]);
    }
    s
}

/// The link's peers: liveness, clock offset (± its bound), frames injected, arrival latency, frame
/// size; then rejections by reason.
pub fn link_table(l: &fastreg_messages::LinkStatusMsg) -> String {
    let mut s = format!(
        "link: sent {} frames ({:.1} kB each)\n{:<12} {:>5} {:>18} {:>9} {:>9} {:>11} {:>9}\n",
        l.sent,
        if l.sent > 0 { l.sent_bytes as f64 / l.sent as f64 / 1e3 } else { 0.0 },
        "peer",
        "alive",
        "clock offset ms",
        "last rx s",
        "frames",
        "latency ms",
        "kB/frame"
    );
    for p in l.peers.iter().take((l.peers_len as usize).min(l.peers.len())) {
        let clock = if p.has_clock == 1 {
            format!("{:+.2} ± {:.2}", p.offset_ns as f64 * 1e-6, p.offset_bound_ns as f64 * 1e-6)
        } else {
            "unknown".into()
        };
        let rx = if p.last_rx_s < 0.0 { "never".into() } else { format!("{:.1}", p.last_rx_s) };
        let _ = writeln!(
            s,
            "{:<12} {:>5} {clock:>18} {rx:>9} {:>9} {:>11.1} {:>9.1}",
            p.name_str(),
            if p.alive == 1 { "yes" } else { "no" },
            p.injected,
            p.last_latency_ms,
            p.last_bytes as f64 / 1e3
        );
    }
    let rej: Vec<String> = fastreg_messages::LinkReject::ALL
        .iter()
        .zip(l.rejected)
        .filter(|(_, n)| *n > 0)
        .map(|(r, n)| format!("{} {n}", r.name()))
        .collect();
    let _ = write!(s, "rejected: {}", if rej.is_empty() { "none".into() } else { rej.join(", ") });
    s
}

pub fn run(a: &StatsArgs) -> Result<()> {
    // the running deployment's token comes from its token file (the supervisor's processes only
    // get it in their environment)
    let prefix = a.prefix.clone().unwrap_or_else(ipc::prefix);
    let no_fleet = format!(
        "no fleet is running under the iceoryx2 prefix `{prefix}` (start one with `fastreg fleet up` or `fastreg demo --prefix`)"
    );
    catch_signals();
    let mut config = ipc::observe(&prefix)?;
    if ipc::alive_nodes(&config)? == 0 {
        eprintln!("stats: {no_fleet}; waiting for one");
        // a fleet that starts later has a token of its own: wait for its token file (or a bare one)
        let wait = Instant::now();
        let limit = if a.duration_s > 0.0 { a.duration_s } else { 15.0 };
        while !stop_requested() && wait.elapsed().as_secs_f64() < limit {
            config = ipc::observe(&prefix)?;
            if ipc::alive_nodes(&config)? > 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let node = ipc::node("stats", &config)?;
    let pairs_svc = ipc::pairs_service(&node)?;
    let pairs = pairs_svc.subscriber_builder().create().or_ipc("pairs subscriber")?;
    let poses_svc = ipc::poses_service(&node)?;
    let poses = poses_svc.subscriber_builder().create().or_ipc("poses subscriber")?;
    let link_svc = ipc::link_service(&node)?;
    let link = link_svc.subscriber_builder().create().or_ipc("link subscriber")?;
    let mut link_status: Option<fastreg_messages::LinkStatusMsg> = None;
    let start = Instant::now();
    let t0 = fastreg_messages::now_ns();
    let mut all: Vec<[u64; STAGES]> = Vec::new();
    let mut e2e: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    let mut trace = Vec::new();
    let mut last_print = Instant::now();
    while !stop_requested() && (a.duration_s <= 0.0 || start.elapsed().as_secs_f64() < a.duration_s) {
        while let Ok(Some(s)) = pairs.receive() {
            let st = s.stamps_ns;
            if st[Stage::MatcherOut as usize] >= st[Stage::Sensor as usize] && st[Stage::Sensor as usize] > 0 {
                let ms = (st[Stage::MatcherOut as usize] - st[Stage::Sensor as usize]) as f64 * 1e-6;
                e2e.entry(s.source).or_default().push(ms);
            }
            if a.trace.is_some() {
                trace_events(&mut trace, s.source, &format!("pair {}→{}", s.source, s.target), &st, t0);
            }
            all.push(st);
        }
        while let Ok(Some(s)) = poses.receive() {
            all.push(s.stamps_ns);
        }
        while let Ok(Some(s)) = link.receive() {
            link_status = Some(*s);
        }
        if last_print.elapsed().as_secs_f64() >= a.interval_s {
            last_print = Instant::now();
            // this reader's own node is the only one: nothing to watch
            if all.is_empty() && ipc::alive_nodes(&config).is_ok_and(|n| n <= 1) {
                if !a.quiet {
                    println!("--- {:.0} s: {no_fleet}", start.elapsed().as_secs_f64());
                }
            } else if !a.quiet {
                println!(
                    "--- {:.0} s, {} messages\n{}\nsensor → pair estimate, per source agent:\n{}",
                    start.elapsed().as_secs_f64(),
                    all.len(),
                    latency_table(&all),
                    per_agent(&e2e)
                );
                if let Some(l) = &link_status {
                    println!("{}", link_table(l));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if all.is_empty() {
        drop((pairs, poses, link, pairs_svc, poses_svc, link_svc, node));
        ipc::tidy(&config, &prefix);
        anyhow::bail!("{no_fleet}: no message arrived in {:.0} s", start.elapsed().as_secs_f64());
    }
    println!("{}\nsensor → pair estimate, per source agent:\n{}", latency_table(&all), per_agent(&e2e));
    if let Some(l) = &link_status {
        println!("{}", link_table(l));
    }
    if let Some(p) = &a.trace {
        let names = [(1, "ingest"), (2, "encoder"), (3, "matcher"), (4, "fusion")];
        let meta: Vec<String> = names
            .iter()
            .map(|(pid, n)| format!(r#"{{"name":"process_name","ph":"M","pid":{pid},"args":{{"name":"{n}"}}}}"#))
            .collect();
        let body = meta.into_iter().chain(trace).collect::<Vec<_>>().join(",\n");
        std::fs::write(p, format!("{{\"traceEvents\":[\n{body}\n]}}\n"))
            .with_context(|| format!("writing {}", p.display()))?;
        println!("trace written to {}", p.display());
    }
    // a stats reader that outlived the fleet leaves nothing behind
    drop((pairs, poses, link, pairs_svc, poses_svc, link_svc, node));
    ipc::tidy(&config, &prefix);
    Ok(())
}

#[cfg(test)]
mod tests {
    use fastreg_messages::{LinkPeer, LinkStatusMsg};

    /// `fastreg stats` shows each peer's clock offset with its bound (or "unknown"), liveness,
    /// frames and rejections by reason.
    #[test]
    fn link_table_shows_offsets_and_rejections() {
        let mut m = LinkStatusMsg { sent: 10, sent_bytes: 1_342_380, peers_len: 2, ..Default::default() };
        let mut b =
            LinkPeer { has_clock: 1, alive: 1, offset_ns: -380_000, offset_bound_ns: 780_000, ..Default::default() };
        b.name[..5].copy_from_slice(b"veh-b");
        b.last_rx_s = 0.1;
        b.injected = 7;
        let mut c = LinkPeer::default();
        c.name[..5].copy_from_slice(b"veh-c");
        m.peers[0] = b;
        m.peers[1] = c;
        m.rejected[fastreg_messages::LinkReject::Replayed as usize] = 2;
        let t = super::link_table(&m);
        let row = |name: &str| t.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("{name} row in\n{t}"));
        assert!(row("veh-b").contains("-0.38 ± 0.78") && row("veh-b").contains("yes"), "{t}");
        assert!(row("veh-c").contains("unknown") && row("veh-c").contains("never"), "{t}");
        assert!(t.contains("sent 10 frames (134.2 kB each)"), "{t}");
        assert!(t.ends_with("rejected: replayed 2"), "{t}");
    }
}
