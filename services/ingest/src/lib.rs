//! Lidar ingest: reads agents' sweeps from a source, voxelises them (0.3 m, semantics §4) and publishes
//! each agent's cloud on `fastreg/agent/<id>/cloud` at sensor rate (or as fast as possible).
//!
//! Sources:
//! - `sim`: the built-in simulator (a town of the test split, vehicles driving its roads, one CODD
//!   lidar each; the sweeps are cast at start-up, then streamed);
//! - `codd:PATH`: a CODD-layout snippet; agents are its vehicle indices;
//! - `kitti:ROOT:SEQ`: a KITTI odometry sequence; agent a is the car `a × --agent-offset` frames
//!   ahead in time (the usual way to make multi-agent pairs from one drive), with ground truth;
//! - `folder:DIR`: `.bin`/`.pcd`/`.ply` files in name order (no ground truth): `DIR/<agent>/` per
//!   agent when such folders exist, else the files of `DIR` for every listed agent.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fastreg_datasets::codd::{CoddFile, get_transform};
use fastreg_datasets::sim::snippet::{SnippetConfig, simulate};
use fastreg_datasets::sim::town::Town;
use fastreg_datasets::sim::{TOWN_HALF, map_style};
use fastreg_messages::ipc::{self, EV_DATA};
use fastreg_messages::{Header, MAX_CLOUD_POINTS, Stage, WirePoint, now_ns};
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{PointCloud, Pose};
use iceoryx2::prelude::*;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Publishes voxelised agent clouds over iceoryx2")]
pub struct Args {
    /// Agents this process publishes (vehicle indices of the source).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    pub agents: Vec<u32>,
    /// `sim` or `codd:PATH`.
    #[arg(long, default_value = "sim")]
    pub source: String,
    /// Simulator town (map number; 21-24 are the test towns).
    #[arg(long, default_value_t = 21)]
    pub map: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames per second; 0 publishes as fast as possible.
    #[arg(long, default_value_t = 5.0)]
    pub rate_hz: f64,
    #[arg(long, default_value_t = 10)]
    pub frames: usize,
    /// Voxel size (m).
    #[arg(long, default_value_t = 0.3)]
    pub voxel: f64,
    /// Seconds to wait before the first frame (lets subscribers connect; the demo's late joiner).
    #[arg(long, default_value_t = 1.0)]
    pub start_delay_s: f64,
    /// First frame of the source to publish.
    #[arg(long, default_value_t = 0)]
    pub first_frame: usize,
    /// Vehicles in the simulated scene (default: the highest agent + 1).
    #[arg(long)]
    pub vehicles: Option<usize>,
    /// KITTI: frames between consecutive agents.
    #[arg(long, default_value_t = 10)]
    pub agent_offset: usize,
    /// Agents that join late, as `AGENT:FRAME`: the agent's publisher appears only at that frame
    /// (runtime membership).
    #[arg(long, value_delimiter = ',')]
    pub late: Vec<String>,
    /// Agents that leave, as `AGENT:FRAME`: the agent's publisher is dropped at that frame and the
    /// agent publishes nothing more (runtime membership).
    #[arg(long, value_delimiter = ',')]
    pub leave: Vec<String>,
    /// A sensor clock shared by vehicles: sweeps are taken at ticks `EPOCH + n / rate` (Unix seconds,
    /// CLOCK_REALTIME) and tick n shows frame `n mod frames` of the source, so vehicles given one
    /// epoch replay one consistent, looping world in step without talking to each other (the
    /// two-vehicle deployment uses 0). Publishing starts at the next tick.
    #[arg(long)]
    pub epoch_unix_s: Option<f64>,
    /// Publish the source's frames this many times over (a looping scene; 0: forever).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
}

/// Frames of every published agent: clouds and ground-truth poses.
struct Source {
    /// `[frame][agent index in Args::agents]`.
    clouds: Vec<Vec<PointCloud>>,
    poses: Vec<Vec<Option<Pose>>>,
}

fn load(a: &Args) -> Result<Source> {
    let need = a.agents.iter().copied().max().map_or(0, |m| m as usize + 1);
    if a.source == "sim" {
        let town = Town::generate(map_style(a.map), u64::from(a.map), TOWN_HALF);
        let cfg = SnippetConfig {
            frames: a.first_frame + a.frames,
            fps: if a.rate_hz > 0.0 { a.rate_hz } else { 5.0 },
            vehicles: Some(a.vehicles.unwrap_or(need).max(need).max(2)),
            pedestrians: Some(4),
            seed: a.seed,
            // the live scene turns smoothly (the data sets keep CODD-like snapped headings)
            turn_smoothing_s: Some(1.0),
            ..Default::default()
        };
        let s = simulate(&town, &cfg, &|_| {});
        let mut clouds = Vec::new();
        let mut poses = Vec::new();
        for f in a.first_frame..a.first_frame + a.frames {
            clouds.push(a.agents.iter().map(|&v| PointCloud::new(s.clouds[f][v as usize].clone())).collect());
            poses.push(a.agents.iter().map(|&v| get_transform(&s.lidar_pose[f][v as usize]).ok()).collect());
        }
        return Ok(Source { clouds, poses });
    }
    if let Some(rest) = a.source.strip_prefix("kitti:") {
        let (root, seq) = rest.rsplit_once(':').context("kitti:ROOT:SEQ")?;
        let s = fastreg_datasets::kitti::Sequence::open(
            std::path::Path::new(root),
            seq.parse().context("sequence number")?,
        )?;
        let mut clouds = Vec::new();
        let mut poses = Vec::new();
        for k in 0..a.frames {
            let mut cs = Vec::new();
            let mut ps = Vec::new();
            for &ag in &a.agents {
                let f = a.first_frame + k + ag as usize * a.agent_offset;
                if f >= s.poses.len() {
                    bail!("kitti sequence {seq} has {} frames; agent {ag} needs frame {f}", s.poses.len());
                }
                cs.push(s.scan(f)?);
                ps.push(Some(s.poses[f] * s.velo_to_cam));
            }
            clouds.push(cs);
            poses.push(ps);
        }
        return Ok(Source { clouds, poses });
    }
    if let Some(dir) = a.source.strip_prefix("folder:") {
        let list = |d: &std::path::Path| -> Result<Vec<std::path::PathBuf>> {
            let mut v: Vec<_> = std::fs::read_dir(d)
                .with_context(|| format!("reading {}", d.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "bin" || e == "pcd" || e == "ply"))
                .collect();
            v.sort();
            Ok(v)
        };
        let root = std::path::Path::new(dir);
        let per_agent: Vec<Vec<std::path::PathBuf>> = a
            .agents
            .iter()
            .map(|ag| {
                let sub = root.join(ag.to_string());
                if sub.is_dir() { list(&sub) } else { list(root) }
            })
            .collect::<Result<_>>()?;
        let n = per_agent.iter().map(Vec::len).min().unwrap_or(0).saturating_sub(a.first_frame).min(a.frames);
        if n == 0 {
            bail!("{dir}: no .bin/.pcd/.ply files");
        }
        let mut clouds = Vec::new();
        for k in 0..n {
            clouds.push(
                per_agent
                    .iter()
                    .map(|files| Ok(fastreg_registration::io::read(&files[a.first_frame + k])?.0))
                    .collect::<Result<Vec<_>>>()?,
            );
        }
        let poses = vec![vec![None; a.agents.len()]; n];
        return Ok(Source { clouds, poses });
    }
    let Some(path) = a.source.strip_prefix("codd:") else {
        bail!("unknown source `{}`: use sim, codd:PATH, kitti:ROOT:SEQ or folder:DIR", a.source);
    };
    let f = CoddFile::open(std::path::Path::new(path))?;
    if need > f.vehicles {
        bail!("{path} has {} vehicles; agent {} asked for", f.vehicles, need - 1);
    }
    let mut clouds = Vec::new();
    let mut poses = Vec::new();
    for fr in a.first_frame..(a.first_frame + a.frames).min(f.frames) {
        let all = f.read_frame(fr)?;
        clouds.push(a.agents.iter().map(|&v| all[v as usize].clone()).collect());
        poses.push(a.agents.iter().map(|&v| get_transform(&f.lidar_pose(fr, v as usize)).ok()).collect());
    }
    Ok(Source { clouds, poses })
}

type Ports = (
    u32,
    ipc::CloudService,
    iceoryx2::port::publisher::Publisher<ipc::Svc, [WirePoint], Header>,
    ipc::EventService,
    iceoryx2::port::notifier::Notifier<ipc::Svc>,
);

pub fn run(a: &Args) -> Result<()> {
    let t0 = Instant::now();
    let src = load(a).context("loading the source")?;
    if src.clouds.is_empty() {
        bail!("the source has no frames from frame {}", a.first_frame);
    }
    tracing::info!(
        agents = ?a.agents,
        frames = src.clouds.len(),
        secs = t0.elapsed().as_secs_f64(),
        "source ready"
    );
    let config = ipc::config()?;
    let node = ipc::node(&format!("ingest_{}", a.agents.first().copied().unwrap_or(0)), &config)?;
    let largest = src.clouds.iter().flatten().map(PointCloud::len).max().unwrap_or(1).clamp(1, MAX_CLOUD_POINTS);
    let (late, leave) = (agent_frames("late", &a.late)?, agent_frames("leave", &a.leave)?);
    let open = |agent: u32| -> Result<Ports> {
        let svc = ipc::cloud_service(&node, agent)?;
        // Static: every cloud is loaded up front, so `largest` bounds every voxelised cloud, and a
        // subscriber maps the segment when it connects. A growing (PowerOfTwo) segment is mapped at
        // the first receive, and is lost if this process has exited by then (iceoryx2 "Lost chunk";
        // seen when a busy encoder reached the last cloud after ingest's 500 ms linger).
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(largest)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| anyhow::anyhow!("cloud publisher of agent {agent}: {e:?}"))?;
        let ev = ipc::event_service(&node, &fastreg_messages::cloud_service(agent))?;
        let notifier = ev.notifier_builder().create().map_err(|e| anyhow::anyhow!("notifier: {e:?}"))?;
        Ok((agent, svc, publisher, ev, notifier))
    };
    let mut ports: Vec<Option<Ports>> = Vec::new();
    for &agent in &a.agents {
        ports.push(if late.contains_key(&agent) { None } else { Some(open(agent)?) });
    }
    std::thread::sleep(Duration::from_secs_f64(a.start_delay_s.max(0.0)));
    let start = Instant::now();
    let start_ns = now_ns();
    let period = if a.rate_hz > 0.0 { 1.0 / a.rate_hz } else { 0.0 };
    let epoch_ns = a.epoch_unix_s.filter(|_| period > 0.0).map(|e| (e * 1e9) as i64);
    let n_frames = src.clouds.len().max(1);
    let first_tick = epoch_ns.map_or(0, |e| {
        let p = (period * 1e9) as i64;
        (fastreg_messages::realtime_ns() - e).max(0) / p + 1
    });
    let steps = if a.repeat == 0 { usize::MAX } else { n_frames.saturating_mul(a.repeat) };
    for step in 0..steps {
        let tick = first_tick as usize + step;
        let k = if epoch_ns.is_some() { tick % n_frames } else { step % n_frames };
        let (clouds, poses) = (&src.clouds[k], &src.poses[k]);
        let sensor_ns = if let Some(e) = epoch_ns {
            let due = e + (period * 1e9 * tick as f64) as i64;
            let wait = due - fastreg_messages::realtime_ns();
            if wait < 0 {
                continue; // this sweep's time has passed
            }
            std::thread::sleep(Duration::from_nanos(wait as u64));
            // the same instant on the monotonic clock the stage stamps use
            (due - (fastreg_messages::realtime_ns() - now_ns() as i64)).max(1) as u64
        } else {
            let due = Duration::from_secs_f64(period * step as f64);
            if let Some(wait) = due.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
            start_ns + due.as_nanos() as u64
        };
        let seq = if epoch_ns.is_some() { tick as u64 } else { (a.first_frame + step) as u64 };
        let _span = tracing::debug_span!("ingest", frame = a.first_frame + k).entered();
        for (i, &agent) in a.agents.iter().enumerate() {
            let gone = leave.get(&agent).is_some_and(|&f| step >= f);
            if ports[i].is_none() && !gone && late.get(&agent).is_some_and(|&f| step >= f) {
                ports[i] = Some(open(agent)?);
                tracing::info!(agent, frame = k, "agent joins");
            }
            if ports[i].is_some() && gone {
                ports[i] = None;
                tracing::info!(agent, frame = k, "agent leaves");
            }
        }
        for (port, (cloud, pose)) in ports.iter().zip(clouds.iter().zip(poses)) {
            let Some((agent, _, publisher, _, notifier)) = port else { continue };
            let mut c = cloud.clone();
            c.retain_finite();
            let v = match voxel_downsample(&c, a.voxel) {
                Ok(v) if !v.is_empty() && v.len() <= MAX_CLOUD_POINTS => v,
                Ok(v) => {
                    tracing::warn!(agent, frame = k, points = v.len(), "cloud empty or too large; not published");
                    continue;
                }
                Err(e) => {
                    tracing::warn!(agent, frame = k, "voxelising failed: {e}");
                    continue;
                }
            };
            let mut sample = publisher
                .loan_slice_uninit(v.len())
                .map_err(|e| anyhow::anyhow!("loaning {} points for agent {agent}: {e:?}", v.len()))?;
            let mut h = Header { agent: *agent, seq, ..Default::default() };
            h.stamps_ns[Stage::Sensor as usize] = sensor_ns;
            if let Some(p) = pose {
                h.gt_world_from_sensor = fastreg_messages::rows_of(p);
                h.has_gt = 1;
            }
            *sample.user_header_mut() = h;
            let pts = &v.points;
            let mut sample = sample.write_from_fn(|i| {
                let p = pts[i];
                WirePoint { x: p.x, y: p.y, z: p.z, intensity: p.intensity }
            });
            sample.user_header_mut().stamps_ns[Stage::Ingest as usize] = now_ns();
            sample.send().map_err(|e| anyhow::anyhow!("sending agent {agent}'s cloud: {e:?}"))?;
            let _ = notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
        }
        tracing::debug!(frame = k, "published");
    }
    tracing::info!(frames = src.clouds.len(), "done");
    // keep the publishers a moment so late subscribers can take the last frame from history
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

/// `AGENT:FRAME` pairs of `--{flag}`.
fn agent_frames(flag: &str, v: &[String]) -> Result<std::collections::BTreeMap<u32, usize>> {
    v.iter()
        .filter(|l| !l.is_empty())
        .map(|l| {
            let (ag, fr) = l.split_once(':').with_context(|| format!("--{flag} {l}: expected AGENT:FRAME"))?;
            Ok((
                ag.parse::<u32>().with_context(|| format!("--{flag} {l}: agent"))?,
                fr.parse::<usize>().with_context(|| format!("--{flag} {l}: frame"))?,
            ))
        })
        .collect()
}
