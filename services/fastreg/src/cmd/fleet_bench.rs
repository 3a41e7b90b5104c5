//! `fastreg fleet bench`: the fleet processes on the simulated test towns, N agents at R Hz for S
//! seconds of sensor time per town, reported as one table: frames, pair estimates by status, right
//! and wrong reported poses by distance, precision and recall, latency per stage, CPU and memory per
//! process. The sweeps are cast once into a cache folder first, so the run measures the fleet, not
//! the simulator.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Context, Result};
use fastreg_messages::{PairMsg, Reason, STAGES, Status};
use fastreg_tracking::replay::{BUCKETS, PAIR_RANGE_M, PairRecord, missed, summarise};

use crate::cli::FleetBenchArgs;
use fastreg_supervisor::score::{
    direct_poses, ground_truth, latency_by_status, latency_table, latest_poses, records_of,
};
use fastreg_supervisor::{Outcome, Scenario};

/// Per town: its outcome's figures that the table adds up.
struct TownRun {
    map: u32,
    records: Vec<PairRecord>,
    direct: Vec<PairRecord>,
    out: Outcome,
    wall_s: f64,
}

pub fn run(a: &FleetBenchArgs) -> Result<()> {
    anyhow::ensure!(a.fleet.agents >= 2, "--agents {}: at least 2", a.fleet.agents);
    anyhow::ensure!(a.fleet.rate_hz > 0.0 && a.seconds > 0.0, "--rate-hz and --seconds must be positive");
    let frames = (a.seconds * a.fleet.rate_hz).round().max(1.0) as usize;
    let weights = super::weights_path(a.fleet.pipeline.weights.as_deref())?;
    let cache = a.fleet.cache_dir();
    println!(
        "fastreg fleet bench: {} agents at {} Hz, {} s ({frames} frames) per town, towns {:?}, policy {}{}, keypoints {}, matching {}, {}{}",
        a.fleet.agents,
        a.fleet.rate_hz,
        a.seconds,
        a.towns,
        a.policy,
        if a.no_tracking { " without tracking" } else { "" },
        a.fleet.pipeline.keypoints,
        a.fleet.pipeline.matching,
        if a.fleet.gnss_sigma_m > 0.0 { format!("GNSS σ {} m", a.fleet.gnss_sigma_m) } else { "no GNSS".into() },
        if a.matcher_args.is_empty() { String::new() } else { format!(", matcher {}", a.matcher_args.join(" ")) }
    );
    println!("{}", super::info::runtime_line());
    let mut runs = Vec::new();
    for &map in &a.towns {
        let t = Instant::now();
        let dir = fastreg_supervisor::cast_drive(a.fleet.agents, frames, a.fleet.rate_hz, map, a.fleet.seed, &cache)?;
        eprintln!("town {map}: sweeps ready in {} ({:.0} s)", dir.display(), t.elapsed().as_secs_f64());
        let log_dir = std::env::temp_dir().join(format!("fastreg-bench-{}-town{map}", std::process::id()));
        let scenario = Scenario {
            weights: weights.clone(),
            prefix: format!("bench{}_{map}_", std::process::id()),
            agents: a.fleet.agents,
            frames,
            rate_hz: a.fleet.rate_hz,
            map,
            seed: a.fleet.seed,
            late: None,
            leave: None,
            keypoints: a.fleet.pipeline.keypoints,
            policy: a.policy,
            no_tracking: a.no_tracking,
            matcher_args: a.matcher_args.clone(),
            matching: a.fleet.pipeline.matching,
            kills: Vec::new(),
            soak: false,
            timeout_s: a.seconds + 120.0,
            drain_s: 2.0,
            buffer: 8,
            cache: Some(cache.clone()),
            keep_clouds: false,
            log_dir: log_dir.clone(),
            warm_up_s: (a.seconds / 4.0).min(30.0),
            record: None,
            gnss_sigma_m: a.fleet.gnss_sigma_m,
        };
        let t = Instant::now();
        let out = scenario.run(&mut |_, _| {})?;
        let wall_s = t.elapsed().as_secs_f64();
        anyhow::ensure!(!out.timed_out, "town {map}: timed out (process logs in {})", log_dir.display());
        if let Some(f) = &out.failed {
            anyhow::bail!("town {map}: {f} exited and is not restarted (process logs in {})", log_dir.display());
        }
        let gt = ground_truth(&out.world);
        let records = records_of(&out.poses, &gt);
        let direct = records_of(&direct_poses(&out.pairs), &gt);
        let s = summarise(&records);
        eprintln!(
            "town {map}: {} registrable agent frames, {} right ({:.3}), precision {:.4}; logs {}",
            s.registrable,
            s.registrable_right,
            s.recall(),
            s.precision(),
            log_dir.display()
        );
        runs.push(TownRun { map, records, direct, out, wall_s });
    }
    print!("{}", table(a, &runs));
    if let Some(path) = &a.records {
        std::fs::write(path, records_csv(&runs)).with_context(|| format!("writing {}", path.display()))?;
        println!("fused poses, one row each: {}", path.display());
    }
    Ok(())
}

fn table(a: &FleetBenchArgs, runs: &[TownRun]) -> String {
    let mut o = String::new();
    let records: Vec<PairRecord> = runs.iter().flat_map(|r| r.records.iter().cloned()).collect();
    let direct: Vec<PairRecord> = runs.iter().flat_map(|r| r.direct.iter().cloned()).collect();
    let (s, d) = (summarise(&records), summarise(&direct));
    let towns = runs.iter().map(|r| r.map.to_string()).collect::<Vec<_>>().join(",");
    o += &format!(
        "\nfleet bench, towns {towns}: {} agents at {} Hz, {} s each\n",
        a.fleet.agents, a.fleet.rate_hz, a.seconds
    );
    // frames
    let published: usize = runs.iter().map(|r| r.out.published.len()).sum();
    let encoded: usize = runs.iter().map(|r| r.out.encoded.len()).sum();
    let unanswered: usize = runs
        .iter()
        .map(|r| {
            let best = latest_poses(&r.out.poses);
            r.records
                .iter()
                .filter(|x| x.registrable() && !best.contains_key(&(x.source as u32, x.frame as u64)))
                .count()
        })
        .sum();
    o += "frames\n";
    o += &format!(
        "  agent frames published {published}, encoded {encoded} (features are computed for global registrations; tracking aligns the clouds)\n"
    );
    o += &format!(
        "  dropped: registrable agent frames with no fused pose (stale or late) {unanswered} of {}\n",
        s.registrable
    );
    // pair estimates
    let mut by_status: BTreeMap<&str, usize> = BTreeMap::new();
    let (mut waiting, mut far) = (0, 0);
    for p in runs.iter().flat_map(|r| &r.out.pairs) {
        if p.status == Status::Unknown as u32 && p.reason == Reason::NoTrack as u32 {
            waiting += 1;
            continue;
        }
        if p.status == Status::Unknown as u32 && p.reason == Reason::GnssOutOfRange as u32 {
            far += 1;
            continue;
        }
        *by_status.entry(Status::try_from(p.status).map_or("?", Status::name)).or_default() += 1;
    }
    o += "pair estimates by status (every pair the matcher published)\n";
    o += &format!(
        "  {}, and {waiting} \"no track yet\" and {far} \"outside range by GNSS\" announcements\n",
        by_status.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
    );
    // accuracy
    o += "fused agent → ego poses against ground truth\n";
    o += "  distance    agent frames   reported right   reported wrong   right among registrable\n";
    for (b, (lo, hi)) in BUCKETS.iter().enumerate() {
        let (r, w, n) = s.by_distance[b];
        let name = if hi.is_finite() { format!("{lo:.0}-{hi:.0} m") } else { format!("> {lo:.0} m") };
        let in_bucket = |x: &&PairRecord| x.gt_distance_m >= *lo && x.gt_distance_m < *hi && x.registrable();
        let reg = records.iter().filter(in_bucket).count();
        let right = records.iter().filter(in_bucket).filter(|x| x.right()).count();
        let share = if reg > 0 { format!("{right}/{reg}") } else { "-".into() };
        o += &format!("  {name:<10} {n:>14} {r:>16} {w:>16} {share:>25}\n");
    }
    o += &format!(
        "  precision of reported poses {:.4} ({}/{})   recall among registrable (≤ {PAIR_RANGE_M} m) {:.3} ({}/{})\n",
        s.precision(),
        s.reported_right,
        s.reported,
        s.recall(),
        s.registrable_right,
        s.registrable
    );
    o += &format!(
        "  direct estimates of the same frames: precision {:.4} ({}/{}), recall {:.3} ({}/{})\n",
        d.precision(),
        d.reported_right,
        d.reported,
        d.recall(),
        d.registrable_right,
        d.registrable
    );
    o += &format!(
        "  fused poses by status: unknown {}, registered {}, tracked {}, predicted {}\n",
        s.by_status[0], s.by_status[1], s.by_status[2], s.by_status[3]
    );
    let (before, after) = runs.iter().map(|r| missed(&r.records)).fold((0, 0), |x, y| (x.0 + y.0, x.1 + y.1));
    o += &format!(
        "  registrable frames not right: {before} before their pair's first right pose, {after} after it (lost, dropped or late)\n"
    );
    for r in runs {
        for x in r.records.iter().filter(|x| x.reported() && !x.right()) {
            let (te, re) = x.error.unwrap_or((f64::NAN, f64::NAN));
            o += &format!(
                "  wrong: town {} frame {} agent {} → {}, {:.1} m apart, {} at confidence {:.3}, {te:.2} m / {re:.2}°\n",
                r.map,
                x.frame,
                x.source,
                x.target,
                x.gt_distance_m,
                x.status.name(),
                x.confidence
            );
        }
    }
    // latency
    let announces = |status: u32, reason: u32| {
        status == Status::Unknown as u32 && Reason::try_from(reason).is_ok_and(Reason::announces)
    };
    let computed = |p: &PairMsg| !announces(p.status, p.reason);
    let mut stamps: Vec<[u64; STAGES]> =
        runs.iter().flat_map(|r| &r.out.pairs).filter(|p| computed(p)).map(|p| p.stamps_ns).collect();
    stamps
        .extend(runs.iter().flat_map(|r| &r.out.poses).filter(|p| !announces(p.status, p.reason)).map(|p| p.stamps_ns));
    o += "latency per stage (every computed estimate and pose)\n";
    o += &latency_table(&stamps);
    o += &latency_by_status(runs.iter().flat_map(|r| &r.out.poses));
    // processes
    o += "processes, per town (CPU as a share of one core over the run; 2 cores are 200 %)\n";
    for r in runs {
        o += &format!("town {} ({:.0} s wall)\n", r.map, r.wall_s);
        o += &r.out.usage.as_ref().map_or(String::new(), fastreg_supervisor::usage::Usage::table);
        if !r.out.restarts.is_empty() {
            o += &format!("restarts: {:?}\n", r.out.restarts);
        }
    }
    o
}

/// Every fused pose of every town as CSV rows, with ground truth.
fn records_csv(runs: &[TownRun]) -> String {
    let mut o = format!("town,{}\n", PairRecord::CSV_HEADER);
    for r in runs {
        for x in &r.records {
            o += &format!("{},{}\n", r.map, x.csv());
        }
    }
    o
}
