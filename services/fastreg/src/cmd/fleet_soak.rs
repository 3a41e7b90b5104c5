//! `fastreg fleet soak`: the fleet on a simulated drive for a long time while a random process is
//! killed with SIGKILL at a fixed interval. Reports every kill with its restart and the time until
//! fused poses of new frames flow again, agents lost, frames dropped during recovery, each process's
//! resident memory after the warm-up and at the end, and what the deployment left in `/dev/shm` and
//! `/tmp/iceoryx2` after the stop.

use std::time::Instant;

use anyhow::Result;
use fastreg_messages::Stage;
use fastreg_registration::rng::SplitMix;

use crate::cli::FleetSoakArgs;
use fastreg_supervisor::Scenario;

/// The processes a soak kills (the supervisor restarts each).
const VICTIMS: [&str; 4] = ["encoder", "matcher", "fusion", "ingest"];

/// Entries of `/dev/shm` and `/tmp/iceoryx2` (recursively) whose name holds `prefix`.
pub fn leftovers(prefix: &str) -> Vec<String> {
    fn walk(dir: &std::path::Path, prefix: &str, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.file_name().is_some_and(|n| n.to_string_lossy().contains(prefix)) {
                out.push(p.display().to_string());
            }
            if p.is_dir() {
                walk(&p, prefix, out);
            }
        }
    }
    let mut out = Vec::new();
    for root in ["/dev/shm", "/tmp/iceoryx2"] {
        walk(std::path::Path::new(root), prefix, &mut out);
    }
    out
}

pub fn run(a: &FleetSoakArgs) -> Result<()> {
    anyhow::ensure!(a.fleet.agents >= 2 && a.seconds > 0.0 && a.kill_every_s > 0.0, "--agents ≥ 2, positive times");
    // the length of `fleet bench --seconds` at the same rate, so both share one cast drive
    let frames = (a.seconds * a.fleet.rate_hz).round().max(1.0) as usize;
    let cache = a.fleet.cache_dir();
    let t = Instant::now();
    let dir = fastreg_supervisor::cast_drive(a.fleet.agents, frames, a.fleet.rate_hz, a.town, a.fleet.seed, &cache)?;
    eprintln!("sweeps ready in {} ({:.0} s)", dir.display(), t.elapsed().as_secs_f64());
    // kills at every interval after the first, the victim drawn at random (seeded)
    let mut rng = SplitMix::new(a.fleet.seed ^ 0x50a4);
    let kills: Vec<(String, f64)> = (1..)
        .map(|k| k as f64 * a.kill_every_s)
        .take_while(|&t| t < a.seconds - 5.0)
        .map(|t| (VICTIMS[rng.below(VICTIMS.len())].to_string(), t))
        .collect();
    let prefix = format!("soak{}_", std::process::id());
    let log_dir = std::env::temp_dir().join(format!("fastreg-soak-{}", std::process::id()));
    let scenario = Scenario {
        weights: super::weights_path(a.fleet.pipeline.weights.as_deref())?,
        prefix: prefix.clone(),
        agents: a.fleet.agents,
        frames,
        rate_hz: a.fleet.rate_hz,
        map: a.town,
        seed: a.fleet.seed,
        late: None,
        leave: None,
        keypoints: a.fleet.pipeline.keypoints,
        policy: fastreg_messages::Policy::Ego,
        no_tracking: false,
        matcher_args: Vec::new(),
        matching: a.fleet.pipeline.matching,
        kills,
        soak: true,
        timeout_s: a.seconds,
        drain_s: 0.0,
        buffer: 8,
        cache: Some(cache),
        keep_clouds: false,
        log_dir: log_dir.clone(),
        warm_up_s: a.kill_every_s.min(30.0),
        record: None,
        gnss_sigma_m: a.fleet.gnss_sigma_m,
    };
    println!(
        "fastreg fleet soak: {} agents at {} Hz for {} s on town {}, a SIGKILL every {} s",
        a.fleet.agents, a.fleet.rate_hz, a.seconds, a.town, a.kill_every_s
    );
    println!("{}", super::info::runtime_line());
    let out = scenario.run(&mut |_, _| {})?;
    let left = leftovers(&prefix);
    // poses by the sensor time of their frame (s since the start) and by when they were published
    let t0 = out.started_ns;
    let secs = |ns: u64| ns.saturating_sub(t0) as f64 * 1e-9;
    let poses: Vec<(u32, f64, f64)> = out
        .poses
        .iter()
        .filter(|p| p.stamps_ns[Stage::Sensor as usize] > 0)
        .map(|p| (p.agent, secs(p.stamps_ns[Stage::Sensor as usize]), secs(p.stamps_ns[Stage::FusionOut as usize])))
        .collect();
    println!("\n{:<24} {:>8} {:>12} {:>14} {:>22}", "kill", "at s", "restart s", "recovery s", "frames without a pose");
    let mut worst = 0.0f64;
    let with_pose: std::collections::BTreeSet<(u32, u64)> = out.poses.iter().map(|p| (p.agent, p.seq)).collect();
    for (name, at) in &out.killed {
        let base = name.split_whitespace().next().unwrap_or("");
        let restart = out.restarted.iter().find(|(n, t)| n == base && t >= at).map(|(_, t)| t - at);
        // recovery: the first pose of a frame sensed after the kill
        let recovered = poses.iter().filter(|p| p.1 > *at).map(|p| p.2).fold(f64::INFINITY, f64::min) - at;
        worst = worst.max(recovered);
        // agent frames sensed between the kill and the recovery that never got a pose
        let dropped = out
            .published
            .iter()
            .filter(|&(&(ag, seq), &sensed)| {
                let t = secs(sensed);
                ag != 0 && t >= *at && t <= at + recovered && !with_pose.contains(&(ag, seq))
            })
            .count();
        println!(
            "{name:<24} {at:>8.1} {:>12} {recovered:>14.2} {dropped:>22}",
            restart.map_or("-".to_string(), |r| format!("{r:.2}"))
        );
    }
    let end = a.seconds;
    let lost: Vec<u32> =
        (1..a.fleet.agents).filter(|ag| !poses.iter().any(|p| p.0 == *ag && p.2 > end - 10.0)).collect();
    println!(
        "\nagents lost (no pose in the last 10 s): {}",
        if lost.is_empty() { "0".to_string() } else { format!("{lost:?}") }
    );
    println!("longest recovery: {worst:.2} s; restarts: {}", out.restarted.len());
    println!("processes (resident memory after the warm-up and at the end):");
    print!("{}", out.usage.as_ref().map_or(String::new(), fastreg_supervisor::usage::Usage::table));
    println!("left in /dev/shm and /tmp/iceoryx2 after the stop: {}", left.len());
    for l in &left {
        println!("  {l}");
    }
    println!("process logs: {}", log_dir.display());
    anyhow::ensure!(lost.is_empty(), "agents lost: {lost:?}");
    Ok(())
}
