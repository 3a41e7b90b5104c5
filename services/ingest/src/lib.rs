//! Lidar ingest: reads agents' sweeps from a source, voxelises them (0.3 m, semantics §4) and publishes
//! each agent's cloud on `fastreg/agent/<id>/cloud` at sensor rate (or as fast as possible).
//!
//! Sources:
//! - `sim`: the built-in simulator (a town of the test split, vehicles driving its roads, one CODD
//!   lidar each; sweeps are cast on a reader thread, `--buffer` frames ahead, or read from a
//!   `--cache` folder);
//! - `codd:PATH`: a CODD-layout snippet; agents are its vehicle indices;
//! - `kitti:ROOT:SEQ`: a KITTI odometry sequence; agent a is the car `a × --agent-offset` frames
//!   ahead in time (the usual way to make multi-agent pairs from one drive), with ground truth;
//! - `folder:DIR`: `.bin`/`.pcd`/`.ply` files in name order (no ground truth): `DIR/<agent>/` per
//!   agent when such folders exist, else the files of `DIR` for every listed agent;
//! - `mcap:PATH`: a ROS 2 bag (MCAP): one `sensor_msgs/PointCloud2` topic per agent (`--topics`, or
//!   every PointCloud2 topic in name order from agent 0), frames grouped by `header.stamp` and
//!   published at the recorded pace (`--rate-hz 0`: as fast as possible), ground truth from an
//!   odometry, pose or TF topic (`--poses`, or any odometry or TF whose child frame is a cloud's frame).

use fastreg_messages::ipc::OrIpc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fastreg_datasets::codd::{CoddFile, get_transform};
use std::sync::mpsc::{Receiver, sync_channel};

use fastreg_bag::plan::{FrameReader, Plan, PoseTopic, Selection};
use fastreg_datasets::sim::cache::SweepCache;
use fastreg_datasets::sim::gnss::Gnss;
use fastreg_datasets::sim::snippet::{Drive, SnippetConfig};
use fastreg_datasets::sim::town::Town;
use fastreg_datasets::sim::{TOWN_HALF, map_style};
use fastreg_messages::ipc::{self, EV_DATA};
use fastreg_messages::{ConfigError, OrConfig};
use fastreg_messages::{Header, MAX_CLOUD_POINTS, Stage, WirePoint, now_ns};
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{PointCloud, Pose};
use iceoryx2::prelude::*;
use std::sync::Arc;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Publishes voxelised agent clouds over iceoryx2")]
pub struct Args {
    /// Agents this process publishes (vehicle indices of the source).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3")]
    pub agents: Vec<u32>,
    /// `sim`, `codd:PATH`, `kitti:ROOT:SEQ`, `folder:DIR` or `mcap:PATH`.
    #[arg(long, default_value = "sim")]
    pub source: String,
    /// Bag: the PointCloud2 topic of each agent, as `TOPIC=AGENT` (default: every PointCloud2 topic
    /// in name order, from agent 0). Only agents also in `--agents` are published.
    #[arg(long, value_delimiter = ',')]
    pub topics: Vec<String>,
    /// Bag: ground-truth pose topics, as `TOPIC[:FRAME][=AGENT]` (`nav_msgs/Odometry`,
    /// `geometry_msgs/PoseStamped` with `=AGENT`, or `tf2_msgs/TFMessage` with `:FRAME`; default:
    /// any odometry or TF whose child frame is an agent's cloud frame).
    #[arg(long, value_delimiter = ',')]
    pub poses: Vec<String>,
    /// Simulator town (map number; 21-24 are the test towns).
    #[arg(long, default_value_t = 21)]
    pub map: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames per second; 0 publishes as fast as possible. A bag keeps its recorded pace unless 0.
    #[arg(long, default_value_t = 5.0)]
    pub rate_hz: f64,
    /// Frames to publish (a bag: 0 publishes all of them).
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
    /// Frames read (or cast) ahead of publishing; publishing starts when they are ready, so a
    /// source slower than real time (the simulator casting many agents) can be buffered whole.
    #[arg(long, default_value_t = 4)]
    pub buffer: usize,
    /// Simulator: a folder of cast sweeps (`fastreg_datasets::sim::cache`), read when present and
    /// written when cast, so that a long drive is cast once.
    #[arg(long)]
    pub cache: Option<std::path::PathBuf>,
    /// Give each cloud a coarse GNSS position made from the source's ground truth, with this 1σ
    /// per horizontal axis (m; a slowly wandering error and white noise, as a V2X message carries
    /// a vehicle's position); 0 sends none. Clouds without ground truth carry none.
    #[arg(long, default_value_t = 0.0)]
    pub gnss_sigma_m: f64,
}

/// One source frame of every published agent: raw clouds (sensor frame) and ground-truth poses,
/// indexed like `Args::agents`.
struct Frame {
    k: usize,
    /// `None`: the agent has no cloud at this instant (a bag's gap, or an unreadable message).
    clouds: Vec<Option<PointCloud>>,
    poses: Vec<Option<Pose>>,
    /// A bag: each agent's stamp before the frame's instant (ns; 0 for the latest), and the
    /// frame's instant after the source's first (ns).
    behind_ns: Vec<i64>,
    at_ns: Option<i64>,
    /// Why clouds are missing (an unreadable message, naming its topic and index).
    problems: Vec<String>,
}

/// A source, opened on the reader thread: frames are read (or cast) one at a time, on demand.
enum Opened {
    Sim {
        drive: Box<Drive>,
        vehicles: Vec<usize>,
        first: usize,
        cache: Option<SweepCache>,
    },
    Kitti {
        seq: Box<fastreg_datasets::kitti::Sequence>,
        first: usize,
        len: usize,
    },
    Folder {
        files: Vec<Vec<std::path::PathBuf>>,
        first: usize,
        len: usize,
    },
    Codd {
        file: Box<CoddFile>,
        vehicles: Vec<usize>,
        first: usize,
        len: usize,
    },
    /// `slots[i]`: the plan's agent slot of `Args::agents[i]`.
    Bag {
        reader: Box<std::sync::Mutex<FrameReader>>,
        slots: Vec<usize>,
        first: usize,
        len: usize,
    },
}

/// A bag's plan, and `--agents` narrowed to the agents it has.
pub fn plan_bag(a: &Args) -> Result<(Args, Arc<Plan>)> {
    let Some(path) = a.source.strip_prefix("mcap:") else { bail!("not a bag source: {}", a.source) };
    let sel = Selection {
        clouds: Selection::parse_clouds(&a.topics).map_err(|e| ConfigError(format!("--topics: {e}")))?,
        poses: a
            .poses
            .iter()
            .filter(|p| !p.is_empty())
            .map(|p| p.parse::<PoseTopic>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| ConfigError(format!("--poses: {e}")))?,
    };
    let plan = Plan::build(std::path::Path::new(path), &sel).map_err(|e| ConfigError(e.to_string()))?;
    for b in plan.bad.iter().take(10) {
        tracing::warn!("{b}; that message is skipped");
    }
    if let Some(t) = &plan.truncated {
        tracing::warn!("{t}; the frames before it are published");
    }
    let mut narrowed = a.clone();
    narrowed.agents = plan.agents.iter().map(|t| t.agent).filter(|id| a.agents.contains(id)).collect();
    if narrowed.agents.is_empty() {
        let have: Vec<String> = plan.agents.iter().map(|t| format!("{}={}", t.topic, t.agent)).collect();
        return Err(ConfigError(format!(
            "{path}: none of agents {:?} has a topic (the bag's: {})",
            a.agents,
            have.join(", ")
        ))
        .into());
    }
    for (t, gt) in plan.agents.iter().zip(&plan.poses) {
        tracing::info!(
            agent = t.agent,
            topic = %t.topic,
            frame = %t.frame_id,
            clouds = t.messages,
            ground_truth = gt.as_ref().map_or("none", |g| g.0.as_str()),
            "bag topic"
        );
    }
    Ok((narrowed, Arc::new(plan)))
}

/// The simulated drive of `a` (every frame of it, also those before `--first-frame`).
fn sim_config(a: &Args, need: usize) -> SnippetConfig {
    SnippetConfig {
        frames: a.first_frame + a.frames,
        fps: if a.rate_hz > 0.0 { a.rate_hz } else { 5.0 },
        vehicles: Some(a.vehicles.unwrap_or(need).max(need).max(2)),
        pedestrians: Some(4),
        seed: a.seed,
        // the live scene turns smoothly (the data sets keep CODD-like snapped headings)
        turn_smoothing_s: Some(1.0),
        ..Default::default()
    }
}

/// The cache key of a simulated drive: everything its sweeps depend on, the planned traffic
/// included (its digest), so that sweeps cast for a drive planned otherwise are never read.
pub fn sim_cache_key<T: std::borrow::Borrow<Town>>(map: u32, cfg: &SnippetConfig, drive: &Drive<T>) -> String {
    format!(
        "town{map}-seed{}-vehicles{}-frames{}-fps{}-drive{:016x}",
        cfg.seed,
        cfg.vehicles.unwrap_or(0),
        cfg.frames,
        cfg.fps,
        drive.digest()
    )
}

/// Casts (or reads from the cache) vehicle `v`'s sweep of frame `f`, caching what it cast.
fn sim_sweep(drive: &Drive, cache: Option<&SweepCache>, f: usize, v: usize) -> Result<(PointCloud, Option<Pose>)> {
    let s = drive.sweep(f, v, false);
    let pose = get_transform(&s.lidar_pose).ok();
    if let Some(c) = cache {
        match c.read(f, v) {
            Ok(Some(points)) => return Ok((PointCloud::new(points), pose)),
            Ok(None) => {}
            Err(e) => tracing::warn!("{e}; casting the sweep again"),
        }
    }
    let points = drive.sweep(f, v, true).points;
    if let Some(c) = cache {
        c.write(f, v, &points)?;
    }
    Ok((PointCloud::new(points), pose))
}

/// Casts every sweep of the drive of `a` into its cache folder under `root` (in parallel), so a
/// later run streams them at sensor rate. Returns the folder.
pub fn precast(a: &Args, root: &std::path::Path) -> Result<std::path::PathBuf> {
    use rayon::prelude::*;
    let need = a.agents.iter().copied().max().map_or(0, |m| m as usize + 1);
    let cfg = sim_config(a, need);
    let town = Town::generate(map_style(a.map), u64::from(a.map), TOWN_HALF);
    let drive = Drive::plan(&town, &cfg);
    let cache = SweepCache::new(root, &sim_cache_key(a.map, &cfg, &drive));
    let jobs: Vec<(usize, usize)> = (a.first_frame..a.first_frame + a.frames)
        .flat_map(|f| a.agents.iter().map(move |&v| (f, v as usize)))
        .collect();
    jobs.par_iter().try_for_each(|&(f, v)| -> Result<()> {
        if cache.read(f, v).ok().flatten().is_none() {
            cache.write(f, v, &drive.sweep(f, v, true).points)?;
        }
        Ok(())
    })?;
    Ok(cache.dir().to_path_buf())
}

fn open_source(a: &Args, plan: Option<&Arc<Plan>>) -> Result<Opened> {
    if let Some(plan) = plan {
        let slots = a
            .agents
            .iter()
            .map(|id| plan.agents.iter().position(|t| t.agent == *id).context("an agent without a topic"))
            .collect::<Result<_>>()?;
        let all = plan.frames.len().saturating_sub(a.first_frame);
        let len = if a.frames == 0 { all } else { all.min(a.frames) };
        let reader = Box::new(std::sync::Mutex::new(FrameReader::new(plan.clone())));
        return Ok(Opened::Bag { reader, slots, first: a.first_frame, len });
    }
    let need = a.agents.iter().copied().max().map_or(0, |m| m as usize + 1);
    let vehicles: Vec<usize> = a.agents.iter().map(|&v| v as usize).collect();
    if a.source == "sim" {
        let cfg = sim_config(a, need);
        let town = Town::generate(map_style(a.map), u64::from(a.map), TOWN_HALF);
        let drive = Box::new(Drive::plan(town, &cfg));
        let cache = a.cache.as_deref().map(|root| SweepCache::new(root, &sim_cache_key(a.map, &cfg, &drive)));
        return Ok(Opened::Sim { drive, vehicles, first: a.first_frame, cache });
    }
    if let Some(rest) = a.source.strip_prefix("kitti:") {
        let (root, seq) = rest.rsplit_once(':').context("kitti:ROOT:SEQ")?;
        let s = fastreg_datasets::kitti::Sequence::open(
            std::path::Path::new(root),
            seq.parse().context("sequence number")?,
        )?;
        let last = a.first_frame + a.frames.saturating_sub(1) + need.saturating_sub(1) * a.agent_offset;
        if last >= s.poses.len() {
            bail!(
                "kitti sequence {seq} has {} frames; {} frames from {} for agents up to {} need frame {last}",
                s.poses.len(),
                a.frames,
                a.first_frame,
                need.saturating_sub(1)
            );
        }
        return Ok(Opened::Kitti { seq: Box::new(s), first: a.first_frame, len: a.frames });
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
        let files: Vec<Vec<std::path::PathBuf>> = a
            .agents
            .iter()
            .map(|ag| {
                let sub = root.join(ag.to_string());
                if sub.is_dir() { list(&sub) } else { list(root) }
            })
            .collect::<Result<_>>()?;
        let len = files.iter().map(Vec::len).min().unwrap_or(0).saturating_sub(a.first_frame).min(a.frames);
        if len == 0 {
            bail!("{dir}: no .bin/.pcd/.ply files");
        }
        return Ok(Opened::Folder { files, first: a.first_frame, len });
    }
    let Some(path) = a.source.strip_prefix("codd:") else {
        bail!("unknown source `{}`: use sim, codd:PATH, kitti:ROOT:SEQ, folder:DIR or mcap:PATH", a.source);
    };
    let f = CoddFile::open(std::path::Path::new(path))?;
    if need > f.vehicles {
        bail!("{path} has {} vehicles; agent {} asked for", f.vehicles, need - 1);
    }
    let len = f.frames.saturating_sub(a.first_frame).min(a.frames);
    Ok(Opened::Codd { file: Box::new(f), vehicles, first: a.first_frame, len })
}

impl Opened {
    fn len(&self) -> usize {
        match self {
            Opened::Sim { drive, first, .. } => drive.frames().saturating_sub(*first),
            Opened::Kitti { len, .. }
            | Opened::Folder { len, .. }
            | Opened::Codd { len, .. }
            | Opened::Bag { len, .. } => *len,
        }
    }

    /// A bag: the time from its first frame to the first again when it repeats (ns).
    fn span_ns(&self) -> Option<i64> {
        let Opened::Bag { reader, first, len, .. } = self else { return None };
        let r = reader.lock().ok()?;
        let p = r.plan();
        let (a, b) = (p.frames.get(*first)?.stamp_ns(), p.frames.get(first + len.checked_sub(1)?)?.stamp_ns());
        Some(b - a + p.period_ns)
    }

    /// Frame `k` of the source (counted from `--first-frame`).
    fn frame(&self, k: usize, a: &Args) -> Result<Frame> {
        if let Opened::Bag { reader, slots, first, .. } = self {
            let mut r = reader.lock().map_err(|_| anyhow::anyhow!("the bag reader panicked"))?;
            let got = r.frame(first + k)?;
            let plan = r.plan();
            let f = &plan.frames[first + k];
            let at = f.stamp_ns();
            let mut out = Frame {
                k,
                clouds: Vec::new(),
                poses: Vec::new(),
                behind_ns: Vec::new(),
                at_ns: Some(at - plan.frames[*first].stamp_ns()),
                problems: Vec::new(),
            };
            for &slot in slots {
                let stamp = f.members[slot].map(|m| m.stamp_ns);
                out.behind_ns.push(stamp.map_or(0, |s| at - s));
                out.poses.push(stamp.and_then(|s| plan.pose(slot, s)));
                out.clouds.push(match got[slot].clone() {
                    None => None,
                    Some(Ok((c, _))) => Some(c),
                    Some(Err(e)) => {
                        out.problems.push(e);
                        None
                    }
                });
            }
            return Ok(out);
        }
        let (clouds, poses): (Vec<PointCloud>, Vec<Option<Pose>>) = match self {
            Opened::Sim { drive, vehicles, first, cache } => vehicles
                .iter()
                .map(|&v| sim_sweep(drive, cache.as_ref(), first + k, v))
                .collect::<Result<Vec<_>>>()?
                .into_iter()
                .unzip(),
            Opened::Kitti { seq, first, .. } => a
                .agents
                .iter()
                .map(|&ag| {
                    let f = first + k + ag as usize * a.agent_offset;
                    Ok((seq.scan(f)?, Some(seq.poses[f] * seq.velo_to_cam)))
                })
                .collect::<Result<Vec<_>>>()?
                .into_iter()
                .unzip(),
            Opened::Folder { files, first, .. } => {
                let clouds = files
                    .iter()
                    .map(|f| Ok(fastreg_registration::io::read(&f[first + k])?.0))
                    .collect::<Result<Vec<_>>>()?;
                let n = clouds.len();
                (clouds, vec![None; n])
            }
            Opened::Codd { file, vehicles, first, .. } => {
                let all = file.read_frame(first + k)?;
                let clouds = vehicles.iter().map(|&v| all[v].clone()).collect();
                let poses = vehicles.iter().map(|&v| get_transform(&file.lidar_pose(first + k, v)).ok()).collect();
                (clouds, poses)
            }
            Opened::Bag { .. } => bail!("a bag frame is read above"),
        };
        let n = clouds.len();
        Ok(Frame {
            k,
            clouds: clouds.into_iter().map(Some).collect(),
            poses,
            behind_ns: vec![0; n],
            at_ns: None,
            problems: Vec::new(),
        })
    }
}

/// What the reader thread sends: the source's length once, then frames in publishing order.
enum Read {
    /// The source's length in frames, and a bag's span (see `Opened::span_ns`).
    Opened(usize, Option<i64>),
    Frame(Box<Frame>),
    Failed(usize, String),
}

/// Starts the reader thread: it opens the source and reads frames `start, start + 1, …` (mod the
/// source's length; `--repeat` times over), at most `--buffer` frames ahead of the publisher.
fn spawn_reader(a: &Args, start: usize, plan: Option<Arc<Plan>>) -> Result<Receiver<Read>> {
    let (tx, rx) = sync_channel::<Read>(a.buffer.max(1));
    let a = a.clone();
    std::thread::Builder::new().name("ingest-reader".into()).spawn(move || {
        let src = match open_source(&a, plan.as_ref()) {
            Ok(s) => s,
            Err(e) => {
                let _ = tx.send(Read::Failed(usize::MAX, format!("{e:#}")));
                return;
            }
        };
        let n = src.len();
        if tx.send(Read::Opened(n, src.span_ns())).is_err() || n == 0 {
            return;
        }
        let steps = if a.repeat == 0 { usize::MAX } else { n.saturating_mul(a.repeat) };
        let mut k = start % n;
        for _ in 0..steps {
            let msg = match src.frame(k, &a) {
                Ok(f) => Read::Frame(Box::new(f)),
                Err(e) => Read::Failed(k, format!("{e:#}")),
            };
            if tx.send(msg).is_err() {
                return; // the publisher is gone
            }
            k = (k + 1) % n;
        }
    })?;
    Ok(rx)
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
    if !(a.gnss_sigma_m.is_finite() && a.gnss_sigma_m >= 0.0) {
        return Err(
            ConfigError(format!("--gnss-sigma-m {}: expected 0 or a positive error (m)", a.gnss_sigma_m)).into()
        );
    }
    let (narrowed, plan) = if a.source.starts_with("mcap:") {
        let (n, p) = plan_bag(a)?;
        (n, Some(p))
    } else {
        (a.clone(), None)
    };
    let a = &narrowed;
    let period = if a.rate_hz > 0.0 { 1.0 / a.rate_hz } else { 0.0 };
    let epoch_ns = a.epoch_unix_s.filter(|_| period > 0.0).map(|e| (e * 1e9) as i64);
    let period_ns = (period * 1e9) as i64;
    // the sensor tick at which publishing starts (a shared clock), else step 0
    let tick_at = move |delay_s: f64| -> usize {
        epoch_ns.map_or(0, |e| {
            let now = fastreg_messages::realtime_ns() + (delay_s * 1e9) as i64;
            ((now - e).max(0) / period_ns.max(1) + 1) as usize
        })
    };
    let delay = a.start_delay_s.max(0.0);
    let rx = spawn_reader(a, tick_at(delay), plan)?;
    let (n_frames, span_ns) = match rx.recv() {
        Ok(Read::Opened(n, span)) if n > 0 => (n, span),
        Ok(Read::Opened(..)) => {
            return Err(ConfigError(format!("the source has no frames from frame {}", a.first_frame)).into());
        }
        Ok(Read::Failed(_, e)) => return Err(ConfigError(format!("loading the source: {e}")).into()),
        _ => bail!("loading the source: the reader stopped"),
    };
    // read ahead: the first `--buffer` frames are ready before the first is published
    let mut ahead: std::collections::VecDeque<Read> = std::collections::VecDeque::new();
    let steps = if a.repeat == 0 { usize::MAX } else { n_frames.saturating_mul(a.repeat) };
    while ahead.len() < a.buffer.max(1).min(steps) {
        match rx.recv() {
            Ok(r) => ahead.push_back(r),
            Err(_) => break,
        }
    }
    let largest = ahead
        .iter()
        .filter_map(
            |r| if let Read::Frame(f) = r { f.clouds.iter().flatten().map(PointCloud::len).max() } else { None },
        )
        .max()
        .unwrap_or(1);
    tracing::info!(
        agents = ?a.agents,
        frames = n_frames,
        read_ahead = ahead.len(),
        secs = t0.elapsed().as_secs_f64(),
        "source ready"
    );
    let config = ipc::config().or_config()?;
    let node = ipc::node(&format!("ingest_{}", a.agents.first().copied().unwrap_or(0)), &config)?;
    // a voxelised cloud has at most the raw cloud's points: twice the largest raw cloud read so far
    // bounds the frames to come (a larger one is skipped and counted)
    let slice_len = largest.saturating_mul(2).clamp(1, MAX_CLOUD_POINTS);
    let (late, leave) = (agent_frames("late", &a.late).or_config()?, agent_frames("leave", &a.leave).or_config()?);
    let open = |agent: u32| -> Result<Ports> {
        let svc = ipc::cloud_service(&node, agent)?;
        // Static: a subscriber maps the segment when it connects. A growing (PowerOfTwo) segment is
        // mapped at the first receive, and is lost if this process has exited by then (iceoryx2
        // "Lost chunk"; seen when a busy encoder reached the last cloud after ingest's linger).
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(slice_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()
            .or_ipc(format!("cloud publisher of agent {agent}"))?;
        let ev = ipc::event_service(&node, &fastreg_messages::cloud_service(agent))?;
        let notifier = ev.notifier_builder().create().or_ipc("notifier")?;
        Ok((agent, svc, publisher, ev, notifier))
    };
    let mut ports: Vec<Option<Ports>> = Vec::new();
    for &agent in &a.agents {
        ports.push(if late.contains_key(&agent) { None } else { Some(open(agent)?) });
    }
    let remaining = delay - t0.elapsed().as_secs_f64();
    // sleeps end early on SIGINT/SIGTERM (iceoryx2's handler), and ingest then stops cleanly, its
    // ports and shared memory released
    let pause = |d: Duration| -> bool { d.is_zero() || node.wait(d).is_ok() };
    if !pause(Duration::from_secs_f64(remaining.max(0.0))) {
        tracing::info!("termination requested before the first frame");
        return Ok(());
    }
    let start = Instant::now();
    let start_ns = now_ns();
    let first_tick = tick_at(0.0);
    let (mut skipped, mut unreadable, mut published) = (0u64, 0u64, 0u64);
    let mut next = move || ahead.pop_front().or_else(|| rx.recv().ok());
    let gnss_model = fastreg_datasets::sim::gnss::GnssModel::with_sigma(a.gnss_sigma_m);
    let mut gnss: Vec<Option<Gnss>> = a
        .agents
        .iter()
        .map(|&agent| (a.gnss_sigma_m > 0.0).then(|| Gnss::new(gnss_model, a.seed, agent as u64)))
        .collect();
    for step in 0..steps {
        let tick = first_tick + step;
        let k = if epoch_ns.is_some() { tick % n_frames } else { step % n_frames };
        // the reader's next frame in order (with a shared clock, frames whose tick passed are skipped)
        let frame = loop {
            match next() {
                Some(Read::Frame(f)) if f.k == k => break Some(f),
                Some(Read::Frame(_)) => {}
                Some(Read::Failed(fk, e)) => {
                    tracing::warn!(frame = fk, "{e}; frame skipped");
                    unreadable += 1;
                    if fk == k {
                        break None;
                    }
                }
                Some(Read::Opened(..)) => {}
                None => bail!("the source reader stopped at frame {k}"),
            }
        };
        let Some(frame) = frame else { continue };
        for p in &frame.problems {
            tracing::warn!(frame = k, "{p}; that agent's cloud is skipped");
            unreadable += 1;
        }
        let sensor_ns = if let Some(e) = epoch_ns {
            let due = e + period_ns * tick as i64;
            let wait = due - fastreg_messages::realtime_ns();
            if wait < 0 {
                skipped += 1;
                continue; // this sweep's time has passed
            }
            if !pause(Duration::from_nanos(wait as u64)) {
                tracing::info!(published, "termination requested");
                return Ok(());
            }
            // the same instant on the monotonic clock the stage stamps use
            (due - (fastreg_messages::realtime_ns() - now_ns() as i64)).max(1) as u64
        } else {
            // a bag at its recorded pace: the frame's instant, each repeat one span later
            let due = match (frame.at_ns, span_ns) {
                (Some(at), Some(span)) if period > 0.0 => {
                    Duration::from_nanos((at + span * (step / n_frames) as i64).max(0) as u64)
                }
                _ => Duration::from_secs_f64(period * step as f64),
            };
            if let Some(wait) = due.checked_sub(start.elapsed())
                && !pause(wait)
            {
                tracing::info!(published, "termination requested");
                return Ok(());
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
        let sensor_s = sensor_ns as f64 * 1e-9;
        for (i, (port, (cloud, pose))) in ports.iter().zip(frame.clouds.iter().zip(&frame.poses)).enumerate() {
            let Some((agent, _, publisher, _, notifier)) = port else { continue };
            let Some(cloud) = cloud else { continue };
            let mut c = cloud.clone();
            c.retain_finite();
            let v = match voxel_downsample(&c, a.voxel) {
                Ok(v) if !v.is_empty() && v.len() <= slice_len => v,
                Ok(v) => {
                    tracing::warn!(agent, frame = k, points = v.len(), "cloud empty or too large; not published");
                    continue;
                }
                Err(e) => {
                    tracing::warn!(agent, frame = k, "voxelising failed: {e}");
                    continue;
                }
            };
            let mut sample =
                publisher.loan_slice_uninit(v.len()).or_ipc(format!("loaning {} points for agent {agent}", v.len()))?;
            let mut h = Header { agent: *agent, seq, ..Default::default() };
            h.stamps_ns[Stage::Sensor as usize] = sensor_ns.saturating_sub(frame.behind_ns[i].max(0) as u64);
            if let Some(p) = pose {
                h.gt_world_from_sensor = fastreg_messages::rows_of(p);
                h.has_gt = 1;
                if let Some(g) = gnss.get_mut(i).and_then(Option::as_mut) {
                    let t = p.translation.vector;
                    h.gnss_world_xyz_m = g.fix(sensor_s, [t.x, t.y, t.z]);
                    h.gnss_sigma_m = g.model().total_sigma_m() as f32;
                    h.has_gnss = 1;
                }
            }
            *sample.user_header_mut() = h;
            let pts = &v.points;
            let mut sample = sample.write_from_fn(|i| {
                let p = pts[i];
                WirePoint { x: p.x, y: p.y, z: p.z, intensity: p.intensity }
            });
            sample.user_header_mut().stamps_ns[Stage::Ingest as usize] = now_ns();
            sample.send().or_ipc(format!("sending agent {agent}'s cloud"))?;
            let _ = notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
            published += 1;
        }
        tracing::debug!(frame = k, "published");
    }
    tracing::info!(frames = n_frames, published, skipped, unreadable, "done");
    // keep the publishers a moment so late subscribers can take the last frame from history
    pause(Duration::from_millis(500));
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
