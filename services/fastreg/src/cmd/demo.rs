//! `fastreg demo`: the fleet on the built-in simulated scene — ingest (4 agents, one joining late),
//! encoder, matcher and fusion as separate processes over iceoryx2 with the shipped weights. Prints
//! each pair's estimate against ground truth, the fused poses and the latency of every stage.

use std::collections::BTreeMap;

use anyhow::{Context, Result, bail};
use fastreg_messages::{PairMsg, PoseMsg, Reason, STAGES, Stage, Status};
use fastreg_registration::Pose;
use fastreg_registration::metrics::{
    OVERLAP_GAMMA, is_success, overlap_ratio_indexed, rotation_error_deg, translation_error,
};
use fastreg_registration::search::BallGrid;
use fastreg_supervisor::score::{
    direct_poses, ground_truth, latency_by_status, latency_table, latest_poses, pose_of, summary_of,
};
use fastreg_tracking::replay::PAIR_RANGE_M;

use crate::cli::DemoArgs;
use crate::plot::{MapPanel, Trajectory};
use fastreg_posegraph::filter::TrackStatus;
use fastreg_posegraph::fleet::{AgentState, merge_clouds};
use fastreg_supervisor::{Outcome, Scenario};

pub fn run(a: &DemoArgs) -> Result<()> {
    anyhow::ensure!(a.agents >= 2, "--agents {}: at least 2", a.agents);
    let last_agent = a.agents - 1;
    // agent 2 leaves (not the ego, not the late joiner)
    let leaving = (a.agents >= 4 && a.leave_frame > 0).then_some(2u32);
    let kills = match &a.kill {
        Some(k) => {
            let (name, secs) =
                k.split_once(':').ok_or_else(|| anyhow::anyhow!("--kill {k}: expected PROCESS:SECONDS"))?;
            vec![(name.to_string(), secs.parse::<f64>().with_context(|| format!("--kill {k}"))?)]
        }
        None => Vec::new(),
    };
    let log_dir = std::env::temp_dir().join(format!("fastreg-demo-{}", std::process::id()));
    let scenario = Scenario {
        weights: super::weights_path(a.pipeline.weights.as_deref())?,
        prefix: a.prefix.clone().unwrap_or_else(|| format!("demo{}_", std::process::id())),
        agents: a.agents,
        frames: a.frames,
        rate_hz: a.rate_hz,
        map: a.map,
        seed: a.seed,
        late: Some((last_agent, a.late_frame)),
        leave: leaving.map(|ag| (ag, a.leave_frame)),
        keypoints: a.pipeline.keypoints,
        policy: a.policy,
        no_tracking: a.no_tracking,
        matcher_args: Vec::new(),
        matching: a.pipeline.matching,
        kills,
        soak: false,
        timeout_s: a.timeout_s,
        drain_s: a.drain_s,
        // the scene is short: every sweep is cast before the first is published
        buffer: a.frames,
        cache: None,
        keep_clouds: true,
        log_dir: log_dir.clone(),
        warm_up_s: 5.0,
        record: a.record.as_deref().map(std::path::absolute).transpose()?,
        gnss_sigma_m: a.gnss_sigma_m,
    };
    println!(
        "fastreg demo: {} agents on simulated town {} (agent {last_agent} joins at frame {}{}), {} frames at {} Hz, weights {}",
        a.agents,
        a.map,
        a.late_frame,
        leaving.map_or(String::new(), |ag| format!(", agent {ag} leaves at frame {}", a.leave_frame)),
        a.frames,
        a.rate_hz,
        scenario.weights.display()
    );
    if a.pairs {
        println!(
            "{:>5} {:>6} {:>7} {:>7} {:>10} {:>6} {:>8} {:>8} {:>4} {:>8}  reason",
            "frame", "pair", "dist m", "overlap", "status", "conf", "TE m", "RE °", "ok", "e2e ms"
        );
    }
    let mut on_pair = |m: &PairMsg, o: &Outcome| {
        if a.pairs {
            println!("{}", pair_line(m, gt_overlap(m, &o.clouds)));
        }
    };
    let out = scenario.run(&mut on_pair)?;
    for (k, _) in &out.killed {
        println!("demo: killed {k} with SIGKILL");
    }
    if out.timed_out {
        eprintln!("demo: timed out after {} s", a.timeout_s);
    }
    let (got_pairs, got_poses, world, clouds) = (&out.pairs, &out.poses, &out.world, &out.clouds);
    let gt = ground_truth(world);
    // fused poses of the last frame
    if let Some(last) = got_poses.iter().map(|p| p.seq).max() {
        println!("\nfused poses in agent 0's frame at frame {last}:");
        for p in latest_poses(got_poses).values().filter(|p| p.seq == last) {
            println!("  {}", pose_line(p, gt.get(&(p.agent, p.seq))));
        }
    }
    if let Some(last) = got_poses.iter().map(|p| p.seq).max() {
        let states: Vec<AgentState> = latest_poses(got_poses)
            .values()
            .filter(|p| p.seq == last && Status::try_from(p.status).is_ok_and(Status::is_reported))
            .map(|p| AgentState {
                agent: p.agent,
                ego_from_agent: Some(pose_of(&p.ego_from_agent)),
                covariance: nalgebra::Matrix6::zeros(),
                status: TrackStatus::Registered,
                age: p.age_s,
            })
            .chain(std::iter::once(AgentState {
                agent: 0,
                ego_from_agent: Some(Pose::identity()),
                covariance: nalgebra::Matrix6::zeros(),
                status: TrackStatus::Registered,
                age: 0.0,
            }))
            .collect();
        let frame: Vec<(u32, Vec<[f32; 4]>)> =
            clouds.iter().filter(|((_, seq), _)| *seq == last).map(|((id, _), c)| (*id, c.clone())).collect();
        let merged = merge_clouds(&frame, &states);
        if let Some(path) = &a.merged_cloud {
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
        let path = a.plot.clone().unwrap_or_else(|| log_dir.join("trajectories.png"));
        match trajectory_map(&path, got_poses, world, &merged, last, a.agents) {
            Ok(()) => println!("true and fused trajectories with the merged cloud of frame {last}: {}", path.display()),
            Err(e) => eprintln!("demo: the trajectory map was not written: {e:#}"),
        }
    }
    let fused = summary_of(got_poses, &gt);
    let direct = summary_of(&direct_poses(got_pairs), &gt);
    println!("\n{}", super::replay::summary_table("fused poses (what the fleet publishes)", &fused));
    println!("{}", super::replay::summary_table("direct agent → ego estimates of the same frames", &direct));
    if a.fusion_table {
        println!("{}", fusion_table(got_poses, got_pairs, &gt));
    }
    if let Some(path) = &a.trace {
        let t0 = got_pairs.iter().map(|p| p.stamps_ns[Stage::Sensor as usize]).filter(|&v| v > 0).min().unwrap_or(0);
        let mut ev = Vec::new();
        for p in got_pairs {
            super::stats::trace_events(&mut ev, p.source, &format!("pair {}→{}", p.source, p.target), &p.stamps_ns, t0);
        }
        std::fs::write(path, format!("{{\"traceEvents\":[\n{}\n]}}\n", ev.join(",\n")))?;
        println!("trace written to {}", path.display());
    }
    let reported = |s: u32| Status::try_from(s).is_ok_and(Status::is_reported);
    // every estimate that was computed (not the "no track yet" or "outside range by GNSS"
    // announcements): the global registrations that abstained passed the encoder too
    let computed =
        |status: u32, reason: u32| reported(status) || !Reason::try_from(reason).is_ok_and(Reason::announces);
    let mut stamps: Vec<[u64; STAGES]> =
        got_poses.iter().filter(|p| computed(p.status, p.reason)).map(|p| p.stamps_ns).collect();
    stamps.extend(got_pairs.iter().filter(|p| computed(p.status, p.reason)).map(|p| p.stamps_ns));
    println!("latency per stage (every computed estimate and pose):\n{}", latency_table(&stamps));
    println!(
        "processes (CPU as a share of one core over the run; 2 cores are 200 %):\n{}",
        out.usage.as_ref().map_or(String::new(), fastreg_supervisor::usage::Usage::table)
    );
    // a tracked pose is the real-time stream; a registered one waited for its global registration
    print!("{}", latency_by_status(got_poses.iter()));
    println!();
    let registrable = gt.values().filter(|g| g.translation.vector.norm() <= PAIR_RANGE_M).count();
    let answered = latest_poses(got_poses)
        .values()
        .filter(|p| gt.get(&(p.agent, p.seq)).is_some_and(|g| g.translation.vector.norm() <= PAIR_RANGE_M))
        .count();
    println!(
        "registrable agent frames without any fused pose (dropped or late): {} of {registrable}",
        registrable.saturating_sub(answered)
    );
    for (name, n) in &out.restarts {
        println!("restarted: {name} ×{n}");
    }
    println!("process logs: {}", log_dir.display());
    if got_pairs.is_empty() {
        bail!("no pair estimate arrived (see the process logs in {})", log_dir.display());
    }
    if let Some(f) = &out.failed {
        bail!("{f} exited and is not restarted (see the process logs in {})", log_dir.display());
    }
    if out.timed_out {
        bail!(
            "timed out after {} s before ingest finished (see the process logs in {})",
            a.timeout_s,
            log_dir.display()
        );
    }
    Ok(())
}

fn status_name(code: u32) -> &'static str {
    Status::try_from(code).map_or("?", Status::name)
}

fn reason_name(code: u32) -> &'static str {
    Reason::try_from(code).map_or("?", Reason::name)
}

/// The bird's-eye map in the world frame: each agent's true trajectory (line) and its fused
/// positions (dots, placed through the ego's true pose), over the merged cloud of frame `last`.
fn trajectory_map(
    path: &std::path::Path,
    poses: &[PoseMsg],
    world: &BTreeMap<(u32, u64), Pose>,
    merged: &[[f32; 4]],
    last: u64,
    agents: u32,
) -> Result<()> {
    let xy = |p: &Pose| (p.translation.x, p.translation.y);
    let fused = latest_poses(poses);
    let mut series = Vec::new();
    for agent in 0..agents {
        series.push(Trajectory {
            name: format!("agent {agent} true"),
            line: true,
            points: world.range((agent, 0)..=(agent, u64::MAX)).map(|(_, p)| xy(p)).collect(),
        });
        if agent == 0 {
            // the ego is the frame the others are fused in
            series.push(Trajectory { name: String::new(), line: false, points: Vec::new() });
            continue;
        }
        let dots = fused
            .values()
            .filter(|p| p.agent == agent && Status::try_from(p.status).is_ok_and(Status::is_reported))
            .filter_map(|p| world.get(&(0, p.seq)).map(|w| xy(&(w * pose_of(&p.ego_from_agent)))))
            .collect();
        series.push(Trajectory { name: format!("agent {agent} fused"), line: false, points: dots });
    }
    let ego = world.get(&(0, last)).copied().unwrap_or_else(Pose::identity);
    let cloud = merged
        .iter()
        .map(|q| {
            let w = ego * nalgebra::Point3::new(f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
            [w.x as f32, w.y as f32, w.z as f32]
        })
        .collect();
    let title = format!("true (lines) and fused (dots) trajectories, merged cloud of frame {last}");
    crate::plot::map_png(path, &MapPanel { title, cloud, series }, 1000)
}

/// The pair's overlap under ground truth: the share of the source's voxels with a target voxel
/// within the voxel size (`metrics::overlap_ratio`), when both clouds are still held.
fn gt_overlap(m: &PairMsg, clouds: &BTreeMap<(u32, u64), Vec<[f32; 4]>>) -> Option<f64> {
    if m.has_gt != 1 {
        return None;
    }
    let xyz = |c: &Vec<[f32; 4]>| -> Vec<[f32; 3]> { c.iter().map(|p| [p[0], p[1], p[2]]).collect() };
    let (s, t) = (clouds.get(&(m.source, m.source_seq))?, clouds.get(&(m.target, m.target_seq))?);
    let target = xyz(t);
    let grid = BallGrid::new(&target, 1.0)?;
    Some(overlap_ratio_indexed(&xyz(s), &grid, &pose_of(&m.gt_target_from_source), OVERLAP_GAMMA))
}

/// One pair estimate against ground truth.
fn pair_line(m: &PairMsg, overlap: Option<f64>) -> String {
    let (est, gt) = (pose_of(&m.target_from_source), pose_of(&m.gt_target_from_source));
    let has_pose = Status::try_from(m.status).is_ok_and(|s| s != Status::Unknown);
    let (te, re) = (translation_error(&est, &gt), rotation_error_deg(&est, &gt));
    let e2e = m.stamps_ns[Stage::MatcherOut as usize].saturating_sub(m.stamps_ns[Stage::Sensor as usize]) as f64 * 1e-6;
    let (dist, err, ok) = if m.has_gt == 1 {
        let ok = if !has_pose {
            "-"
        } else if is_success(te, re) {
            "yes"
        } else {
            "no"
        };
        let err = if has_pose { format!("{te:>8.3} {re:>8.3}") } else { format!("{:>8} {:>8}", "-", "-") };
        (format!("{:.1}", gt.translation.vector.norm()), err, ok)
    } else {
        ("?".into(), format!("{:>8} {:>8}", "?", "?"), "?")
    };
    let overlap = overlap.map_or("?".to_string(), |o| format!("{o:.2}"));
    // the ego's frame, and the source's when the estimate pairs different frames
    let frame = if m.source_seq == m.target_seq {
        m.target_seq.to_string()
    } else {
        format!("{}:{}", m.target_seq, m.source_seq)
    };
    format!(
        "{frame:>5} {:>6} {dist:>7} {overlap:>7} {:>10} {:>6.3} {err} {ok:>4} {e2e:>8.1}  {}",
        format!("{}→{}", m.source, m.target),
        status_name(m.status),
        m.confidence,
        reason_name(m.reason)
    )
}

fn pose_line(p: &PoseMsg, gt: Option<&Pose>) -> String {
    let est = pose_of(&p.ego_from_agent);
    let head = format!("agent {}: {:<10} confidence {:.3}", p.agent, status_name(p.status), p.confidence);
    match gt {
        Some(g) if p.status != Status::Unknown as u32 => format!(
            "{head}  TE {:.3} m, RE {:.3}° ({:.1} m away)",
            translation_error(&est, g),
            rotation_error_deg(&est, g),
            g.translation.vector.norm()
        ),
        Some(g) => format!("{head}  {} ({:.1} m away)", reason_name(p.reason), g.translation.vector.norm()),
        None => head,
    }
}

/// Every fused pose against the direct estimate of the same agent and frame.
fn fusion_table(poses: &[PoseMsg], pairs: &[PairMsg], gt: &BTreeMap<(u32, u64), Pose>) -> String {
    let direct = latest_poses(&direct_poses(pairs));
    let mut s =
        format!("{:>5} {:>5} {:>10} {:>13} {:>10} {:>13}\n", "frame", "agent", "fused", "m / °", "direct", "m / °");
    for ((agent, seq), p) in latest_poses(poses) {
        let Some(g) = gt.get(&(agent, seq)) else { continue };
        let err = |m: &PoseMsg| {
            if m.status == Status::Unknown as u32 {
                "-".to_string()
            } else {
                let e = pose_of(&m.ego_from_agent);
                format!("{:.2} / {:.1}", translation_error(&e, g), rotation_error_deg(&e, g))
            }
        };
        let (ds, de) = direct.get(&(agent, seq)).map_or(("-", "-".to_string()), |d| (status_name(d.status), err(d)));
        s += &format!("{seq:>5} {agent:>5} {:>10} {:>13} {ds:>10} {de:>13}\n", status_name(p.status), err(&p));
    }
    s
}
