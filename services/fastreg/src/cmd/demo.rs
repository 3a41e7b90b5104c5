//! `fastreg demo`: the fleet on the built-in simulated scene — ingest (4 agents, one joining late),
//! encoder, matcher and fusion as separate processes over iceoryx2 with the shipped weights. Prints
//! each pair's estimate against ground truth, the fused poses and the latency of every stage.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use fastreg_messages::ipc;
use fastreg_messages::{PairMsg, PoseMsg, Rows, STAGES, Stage};

/// Wire rows as a pose (identity for rows that are not a rigid transform; printed as a failure).
fn pose_of(r: &Rows) -> Pose {
    fastreg_messages::pose_of(r).unwrap_or_else(Pose::identity)
}
use fastreg_registration::Pose;
use fastreg_registration::metrics::{is_success, rotation_error_deg, translation_error};

use super::fleet::{FleetFile, ProcessSpec, Restart, Supervisor, catch_signals, stop_requested};
use crate::cli::DemoArgs;
use fastreg_fusion::filter::TrackStatus;
use fastreg_fusion::fleet::{AgentState, merge_clouds};

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

/// Per-stage latency rows (ms) from messages' stage stamps: `(name, from, to)`.
const SPANS: [(&str, Stage, Stage); 9] = [
    ("ingest (voxelise + publish)", Stage::Sensor, Stage::Ingest),
    ("ingest → encoder", Stage::Ingest, Stage::EncoderIn),
    ("encode + self attention", Stage::EncoderIn, Stage::EncoderOut),
    ("encoder → matcher", Stage::EncoderOut, Stage::MatcherIn),
    ("match (cross att. + RANSAC)", Stage::MatcherIn, Stage::MatcherOut),
    ("matcher → fusion", Stage::MatcherOut, Stage::FusionIn),
    ("fuse", Stage::FusionIn, Stage::FusionOut),
    ("sensor → pair estimate", Stage::Sensor, Stage::MatcherOut),
    ("sensor → fused pose", Stage::Sensor, Stage::FusionOut),
];

pub fn latency_table(stamps: &[[u64; STAGES]]) -> String {
    let mut s = format!("{:<30} {:>6} {:>8} {:>8} {:>8} {:>8}\n", "stage", "n", "p50 ms", "p95 ms", "p99 ms", "max ms");
    for (name, a, b) in SPANS {
        let mut v: Vec<f64> = stamps
            .iter()
            .filter(|st| st[a as usize] > 0 && st[b as usize] >= st[a as usize])
            .map(|st| (st[b as usize] - st[a as usize]) as f64 * 1e-6)
            .collect();
        let n = v.len();
        let (p50, p95, p99) = (pct(&mut v, 0.5), pct(&mut v, 0.95), pct(&mut v, 0.99));
        let max = v.last().copied().unwrap_or(f64::NAN);
        s += &format!("{name:<30} {n:>6} {p50:>8.1} {p95:>8.1} {p99:>8.1} {max:>8.1}\n");
    }
    s
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let weights = super::weights_path(a.weights.as_deref())?;
    let prefix = a.prefix.clone().unwrap_or_else(|| format!("demo{}_", std::process::id()));
    anyhow::ensure!(a.agents >= 2, "--agents {}: at least 2", a.agents);
    let last_agent = a.agents - 1;
    let late = format!("{last_agent}:{}", a.late_frame);
    let agent_list = (0..a.agents).map(|i| i.to_string()).collect::<Vec<_>>().join(",");
    let vehicles = a.agents.to_string();
    let rate = format!("{}", a.rate_hz);
    let frames = format!("{}", a.frames);
    let map = format!("{}", a.map);
    let seed = format!("{}", a.seed);
    let keypoints = a.keypoints.to_string();
    let spec = |name: &str, binary: &str, args: &[&str], delay: f64| ProcessSpec {
        name: name.into(),
        binary: binary.into(),
        args: args.iter().map(|s| s.to_string()).collect(),
        restart: if name == "ingest" { Restart::Never } else { Restart::OnFailure },
        start_delay_s: delay,
    };
    let fleet = FleetFile {
        prefix: prefix.clone(),
        weights: Some(weights.clone()),
        processes: vec![
            spec("fusion", "fastreg-fusion", &["--ego", "0"], 0.0),
            spec("matcher", "fastreg-matcher", &["--ego", "0", "--policy", &a.policy], 0.0),
            spec("encoder", "fastreg-encoder", &["--keypoints", &keypoints], 0.3),
            spec(
                "ingest",
                "fastreg-ingest",
                &[
                    "--agents",
                    &agent_list,
                    "--vehicles",
                    &vehicles,
                    "--late",
                    &late,
                    "--frames",
                    &frames,
                    "--rate-hz",
                    &rate,
                    "--map",
                    &map,
                    "--seed",
                    &seed,
                    "--start-delay-s",
                    "1.5",
                ],
                0.0,
            ),
        ],
    };
    // this process's own node joins the demo's deployment (read by `ipc::config`)
    // SAFETY: set before any other thread exists; nothing else reads the environment concurrently.
    unsafe {
        std::env::set_var(ipc::PREFIX_ENV, &prefix);
    }
    let config = ipc::config()?;
    let node = ipc::node("demo", &config)?;
    let pairs_svc = ipc::pairs_service(&node)?;
    let pairs = pairs_svc.subscriber_builder().create().map_err(|e| anyhow::anyhow!("pairs subscriber: {e:?}"))?;
    let poses_svc = ipc::poses_service(&node)?;
    let poses = poses_svc.subscriber_builder().create().map_err(|e| anyhow::anyhow!("poses subscriber: {e:?}"))?;
    // the agents' clouds, kept (copied) for the merged cloud
    let mut cloud_subs = Vec::new();
    if a.merged_cloud.is_some() {
        for id in 0..a.agents {
            let svc = ipc::cloud_service(&node, id)?;
            let sub = svc.subscriber_builder().create().map_err(|e| anyhow::anyhow!("cloud subscriber: {e:?}"))?;
            cloud_subs.push((id, svc, sub));
        }
    }
    let mut clouds: BTreeMap<(u32, u64), Vec<[f32; 4]>> = BTreeMap::new();
    let log_dir = std::env::temp_dir().join(format!("fastreg-demo-{}", std::process::id()));
    catch_signals();
    println!(
        "fastreg demo: {} agents on simulated town {} (agent {last_agent} joins at frame {}), {} frames at {} Hz, weights {}",
        a.agents,
        a.map,
        a.late_frame,
        a.frames,
        a.rate_hz,
        weights.display()
    );
    let kill = match &a.kill {
        Some(k) => {
            let (name, secs) =
                k.split_once(':').ok_or_else(|| anyhow::anyhow!("--kill {k}: expected PROCESS:SECONDS"))?;
            anyhow::ensure!(fleet.processes.iter().any(|p| p.name == name), "--kill {k}: no process `{name}`");
            Some((name.to_string(), secs.parse::<f64>().map_err(|e| anyhow::anyhow!("--kill {k}: {e}"))?))
        }
        None => None,
    };
    let mut killed = false;
    let mut sup = Supervisor::start(&fleet, Some(&log_dir))?;
    let mut got_pairs: Vec<PairMsg> = Vec::new();
    let mut got_poses: Vec<PoseMsg> = Vec::new();
    let mut done_at: Option<Instant> = None;
    let started = Instant::now();
    println!("{:>5} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}", "frame", "pair", "TE m", "RE °", "ok", "inliers", "e2e ms");
    while !stop_requested() {
        sup.poll()?;
        if let Some((name, at)) = &kill
            && !killed
            && started.elapsed().as_secs_f64() >= *at
            && let Some(pid) = sup.pid(name)
        {
            // SAFETY: kill(2) on a child of ours.
            unsafe {
                libc::kill(pid as libc::pid_t, libc::SIGKILL);
            }
            killed = true;
            println!("demo: killed {name} (pid {pid}) with SIGKILL");
        }
        while let Ok(Some(s)) = pairs.receive() {
            let m = *s;
            let (est, gt) = (pose_of(&m.target_from_source), pose_of(&m.gt_target_from_source));
            let (te, re) = (translation_error(&est, &gt), rotation_error_deg(&est, &gt));
            let e2e = (m.stamps_ns[Stage::MatcherOut as usize].saturating_sub(m.stamps_ns[Stage::Sensor as usize]))
                as f64
                * 1e-6;
            println!(
                "{:>5} {:>8} {:>8.3} {:>8.3} {:>8} {:>8} {:>9.1}",
                m.target_seq,
                format!("{}→{}", m.source, m.target),
                te,
                re,
                if m.has_gt == 1 { if is_success(te, re) { "yes" } else { "no" } } else { "?" },
                m.inliers,
                e2e
            );
            got_pairs.push(m);
        }
        while let Ok(Some(s)) = poses.receive() {
            got_poses.push(*s);
        }
        for (id, _, sub) in &cloud_subs {
            while let Ok(Some(s)) = sub.receive() {
                let seq = s.user_header().seq;
                clouds.insert((*id, seq), s.payload().iter().map(|p| [p.x, p.y, p.z, p.intensity]).collect());
                // keep the last few frames only
                while clouds.len() > 4 * a.agents as usize {
                    let Some(k) = clouds.keys().next().copied() else { break };
                    clouds.remove(&k);
                }
            }
        }
        if done_at.is_none() && sup.finished("ingest") {
            done_at = Some(Instant::now());
        }
        if done_at.is_some_and(|t| t.elapsed() > Duration::from_secs_f64(a.drain_s)) {
            break;
        }
        if started.elapsed() > Duration::from_secs_f64(a.timeout_s) {
            eprintln!("demo: timed out after {} s", a.timeout_s);
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    sup.stop(Duration::from_secs(3));
    let restarts: Vec<_> = sup.restarts().into_iter().filter(|r| r.1 > 0).collect();
    drop(sup);
    drop(cloud_subs);
    drop((pairs, poses, pairs_svc, poses_svc, node));
    ipc::remove_leftovers(&prefix);
    // fused poses of the last fused frame, against ground truth from that frame's pairs
    if let Some(last) = got_poses.iter().map(|p| p.seq).max() {
        println!("\nfused poses in agent 0's frame at frame {last}:");
        let gt: BTreeMap<u32, Pose> = got_pairs
            .iter()
            .filter(|p| p.target == 0 && p.target_seq == last && p.has_gt == 1)
            .map(|p| (p.source, pose_of(&p.gt_target_from_source)))
            .collect();
        for p in got_poses.iter().filter(|p| p.seq == last) {
            let est = pose_of(&p.ego_from_agent);
            let status = ["unknown", "registered", "predicted", "lost"].get(p.status as usize).copied().unwrap_or("?");
            match gt.get(&p.agent) {
                Some(g) => println!(
                    "  agent {}: {status:<10} TE {:.3} m, RE {:.3}°",
                    p.agent,
                    translation_error(&est, g),
                    rotation_error_deg(&est, g)
                ),
                None => println!("  agent {}: {status}", p.agent),
            }
        }
    }
    if let (Some(path), Some(last)) = (&a.merged_cloud, got_poses.iter().map(|p| p.seq).max()) {
        let states: Vec<AgentState> = got_poses
            .iter()
            .filter(|p| p.seq == last && (p.status == 1 || p.status == 2))
            .map(|p| AgentState {
                agent: p.agent,
                ego_from_agent: Some(pose_of(&p.ego_from_agent)),
                covariance: nalgebra::Matrix6::zeros(),
                status: TrackStatus::Registered,
                age: p.age_s,
            })
            .collect();
        let frame: Vec<(u32, Vec<[f32; 4]>)> =
            clouds.iter().filter(|((_, seq), _)| *seq == last).map(|((id, _), c)| (*id, c.clone())).collect();
        let merged = merge_clouds(&frame, &states);
        let cloud = fastreg_registration::PointCloud::new(
            merged.iter().map(|p| fastreg_registration::Point::new(p[0], p[1], p[2], p[3])).collect(),
        );
        fastreg_registration::io::write_by_extension(path, &cloud)?;
        println!(
            "merged cloud of frame {last} ({} agents with a pose, {} points) written to {}",
            states.len(),
            cloud.len(),
            path.display()
        );
    }
    let with_gt: Vec<&PairMsg> = got_pairs.iter().filter(|p| p.has_gt == 1).collect();
    let ok = with_gt
        .iter()
        .filter(|p| {
            let (e, g) = (pose_of(&p.target_from_source), pose_of(&p.gt_target_from_source));
            is_success(translation_error(&e, &g), rotation_error_deg(&e, &g))
        })
        .count();
    println!("\n{} pair estimates, {ok} within 0.6 m / 5° of ground truth", got_pairs.len());
    // fused poses against the direct pairwise estimates of the same agent and frame (issue 7's check)
    let gt_of: BTreeMap<(u32, u64), Pose> = got_pairs
        .iter()
        .filter(|p| p.target == 0 && p.has_gt == 1 && p.source_seq == p.target_seq)
        .map(|p| ((p.source, p.target_seq), pose_of(&p.gt_target_from_source)))
        .collect();
    let direct: BTreeMap<(u32, u64), Pose> = got_pairs
        .iter()
        .filter(|p| p.target == 0 && p.source_seq == p.target_seq)
        .map(|p| ((p.source, p.target_seq), pose_of(&p.target_from_source)))
        .collect();
    let (mut n, mut fused_ok, mut direct_ok) = (0usize, 0usize, 0usize);
    for p in got_poses.iter().filter(|p| p.agent != 0 && (p.status == 1 || p.status == 2)) {
        let Some(g) = gt_of.get(&(p.agent, p.seq)) else { continue };
        n += 1;
        let f = pose_of(&p.ego_from_agent);
        fused_ok += usize::from(is_success(translation_error(&f, g), rotation_error_deg(&f, g)));
        if a.fusion_table {
            if n == 1 {
                println!("{:>5} {:>5} {:>10} {:>13} {:>13}", "frame", "agent", "status", "fused m / °", "direct m / °");
            }
            let status = if p.status == 1 { "registered" } else { "predicted" };
            let direct = direct
                .get(&(p.agent, p.seq))
                .map_or("-".into(), |d| format!("{:.2} / {:.1}", translation_error(d, g), rotation_error_deg(d, g)));
            println!(
                "{:>5} {:>5} {status:>10} {:>13} {direct:>13}",
                p.seq,
                p.agent,
                format!("{:.2} / {:.1}", translation_error(&f, g), rotation_error_deg(&f, g))
            );
        }
        if let Some(d) = direct.get(&(p.agent, p.seq)) {
            direct_ok += usize::from(is_success(translation_error(d, g), rotation_error_deg(d, g)));
        }
    }
    if n > 0 {
        println!(
            "fused poses: {fused_ok}/{n} within 0.6 m / 5° (the direct agent→ego estimates of the same frames: {direct_ok}/{n})"
        );
    }
    if let Some(path) = &a.trace {
        let t0 = got_pairs.iter().map(|p| p.stamps_ns[Stage::Sensor as usize]).filter(|&v| v > 0).min().unwrap_or(0);
        let mut ev = Vec::new();
        for p in &got_pairs {
            super::live::trace_events(&mut ev, p.source, &format!("pair {}→{}", p.source, p.target), &p.stamps_ns, t0);
        }
        std::fs::write(path, format!("{{\"traceEvents\":[\n{}\n]}}\n", ev.join(",\n")))?;
        println!("trace written to {}", path.display());
    }
    let mut stamps: Vec<[u64; STAGES]> = got_poses.iter().map(|p| p.stamps_ns).collect();
    stamps.extend(got_pairs.iter().map(|p| p.stamps_ns));
    println!("\nlatency per stage (pairs and fused poses):\n{}", latency_table(&stamps));
    for (name, n) in &restarts {
        println!("restarted: {name} ×{n}");
    }
    println!("process logs: {}", log_dir.display());
    if got_pairs.is_empty() {
        bail!("no pair estimate arrived (see the process logs in {})", log_dir.display());
    }
    Ok(())
}
