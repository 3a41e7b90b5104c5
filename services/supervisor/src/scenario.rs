//! One run of the fleet on a simulated scene, watched from outside: the processes of the demo and
//! of `fleet bench` (ingest, encoder, matcher, fusion over iceoryx2), started and supervised here,
//! with every cloud, feature, pair estimate and fused pose they publish collected for the report.

use fastreg_messages::ipc::OrIpc;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use fastreg_messages::ipc;
use fastreg_messages::{PairMsg, PoseMsg};
use fastreg_registration::Pose;

use crate::supervisor::{FleetFile, ProcessSpec, Restart, Supervisor, catch_signals, stop_requested};
use crate::usage::Usage;

/// The fleet's processes, as the supervisor names them.
pub const PROCESSES: [&str; 4] = ["ingest", "encoder", "matcher", "fusion"];

/// A simulated fleet run.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub weights: PathBuf,
    pub prefix: String,
    pub agents: u32,
    pub frames: usize,
    pub rate_hz: f64,
    pub map: u32,
    pub seed: u64,
    /// `(agent, frame)` at which one agent joins, and one leaves.
    pub late: Option<(u32, usize)>,
    pub leave: Option<(u32, usize)>,
    pub keypoints: fastreg_network::Centres,
    pub policy: fastreg_messages::Policy,
    pub no_tracking: bool,
    /// Further options of the matcher process (a setting measured against the default).
    pub matcher_args: Vec<String>,
    /// The matcher's pair matching (`--matching`).
    pub matching: fastreg_network::pipeline::PairMatching,
    /// Fault injection: kill these processes with SIGKILL, each so many seconds in.
    pub kills: Vec<(String, f64)>,
    /// Soak mode: ingest follows a shared sensor clock and is restarted like the others (a
    /// restarted ingest resumes at the current tick), and the run ends after `timeout_s`.
    pub soak: bool,
    pub timeout_s: f64,
    /// Seconds to keep collecting after ingest finished.
    pub drain_s: f64,
    /// Frames ingest reads ahead (all of a short scene: its sweeps are cast before the run).
    pub buffer: usize,
    /// A folder of cast sweeps for ingest (`--cache`).
    pub cache: Option<PathBuf>,
    /// Keep the agents' clouds of the last frames (ground-truth overlap, merged cloud, map).
    pub keep_clouds: bool,
    pub log_dir: PathBuf,
    /// Seconds after the start at which the processes' warm resident set is read.
    pub warm_up_s: f64,
    /// Record the run (`fastreg-recorder`) into this MCAP.
    pub record: Option<PathBuf>,
    /// Each agent's GNSS error, 1σ per horizontal axis (m; ingest's `--gnss-sigma-m`, 0: no GNSS).
    pub gnss_sigma_m: f64,
}

/// What the run published, and what it cost.
#[derive(Debug, Default)]
pub struct Outcome {
    pub pairs: Vec<PairMsg>,
    pub poses: Vec<PoseMsg>,
    /// True `world_from_sensor` per (agent, frame), from the clouds' headers.
    pub world: BTreeMap<(u32, u64), Pose>,
    /// The last eight frames' clouds per (agent, frame), when kept.
    pub clouds: BTreeMap<(u32, u64), Vec<[f32; 4]>>,
    /// Agent frames published by ingest (with their sensor stamps), and those the encoder encoded.
    pub published: BTreeMap<(u32, u64), u64>,
    pub encoded: BTreeSet<(u32, u64)>,
    pub usage: Option<Usage>,
    pub restarts: Vec<(String, u32)>,
    pub timed_out: bool,
    /// Each kill: the process (with its pid) and the seconds since the start it was sent at.
    pub killed: Vec<(String, f64)>,
    /// Each restart: the process and the seconds since the start.
    pub restarted: Vec<(String, f64)>,
    /// When the run started (stage stamps are on the same monotonic clock).
    pub started_ns: u64,
    /// A process that failed and is not restarted (ingest, which is never restarted).
    pub failed: Option<String>,
}

impl Scenario {
    fn fleet(&self) -> FleetFile {
        let spec = |name: &str, binary: &str, args: Vec<String>, delay: f64| ProcessSpec {
            name: name.into(),
            binary: binary.into(),
            args,
            restart: if name == "ingest" && !self.soak { Restart::Never } else { Restart::OnFailure },
            start_delay_s: delay,
        };
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let matching = self.matching.to_string();
        let mut matcher = s(&["--ego", "0", "--policy", self.policy.name(), "--matching", &matching]);
        let keypoints = self.keypoints.to_string();
        let mut encoder = s(&["--keypoints", &keypoints]);
        matcher.extend(self.matcher_args.iter().cloned());
        if self.no_tracking {
            matcher.push("--no-tracking".into());
            encoder.extend(s(&["--encode", "all"]));
        } else {
            encoder.extend(s(&["--nice", "5"]));
        }
        let agent_list = (0..self.agents).map(|i| i.to_string()).collect::<Vec<_>>().join(",");
        let at = |v: Option<(u32, usize)>| v.map_or(String::new(), |(a, f)| format!("{a}:{f}"));
        let mut ingest = s(&[
            "--agents",
            &agent_list,
            "--vehicles",
            &self.agents.to_string(),
            "--late",
            &at(self.late),
            "--leave",
            &at(self.leave),
            "--frames",
            &self.frames.to_string(),
            "--rate-hz",
            &self.rate_hz.to_string(),
            "--map",
            &self.map.to_string(),
            "--seed",
            &self.seed.to_string(),
            "--start-delay-s",
            "1.5",
            "--buffer",
            &self.buffer.to_string(),
            "--gnss-sigma-m",
            &self.gnss_sigma_m.to_string(),
        ]);
        if let Some(c) = &self.cache {
            ingest.extend(["--cache".to_string(), c.display().to_string()]);
        }
        if self.soak {
            // a shared clock from a moment ahead of the start: tick n is frame n of the drive, also
            // for an ingest restarted in the middle
            let epoch = fastreg_messages::realtime_ns() as f64 * 1e-9 + 2.0;
            ingest.extend(["--epoch-unix-s".to_string(), format!("{epoch:.3}"), "--repeat".into(), "0".into()]);
        }
        let mut processes = vec![
            spec("fusion", "fastreg-fusion", s(&["--ego", "0"]), 0.0),
            spec("matcher", "fastreg-matcher", matcher, 0.0),
            spec("encoder", "fastreg-encoder", encoder, 0.3),
            spec("ingest", "fastreg-ingest", ingest, 0.0),
        ];
        if let Some(out) = &self.record {
            processes.insert(0, crate::supervisor::recorder_spec(out, 0));
        }
        FleetFile { prefix: self.prefix.clone(), weights: Some(self.weights.clone()), processes }
    }

    /// Runs the fleet until ingest has published every frame (and `drain_s` more), calling
    /// `on_pair` for every pair estimate as it arrives.
    pub fn run(&self, on_pair: &mut dyn FnMut(&PairMsg, &Outcome)) -> Result<Outcome> {
        let fleet = self.fleet();
        for (name, _) in &self.kills {
            anyhow::ensure!(fleet.processes.iter().any(|p| &p.name == name), "--kill: no process `{name}`");
        }
        // this process's own node joins the run's deployment (read by `ipc::config`)
        // SAFETY: set before this process starts threads of its own; nothing reads it concurrently.
        unsafe {
            std::env::set_var(ipc::PREFIX_ENV, &self.prefix);
            std::env::set_var(ipc::TOKEN_ENV, ipc::new_token());
        }
        let config = ipc::config()?;
        let node = ipc::node("demo", &config)?;
        let pairs_svc = ipc::pairs_service(&node)?;
        let pairs = pairs_svc.subscriber_builder().create().or_ipc("pairs subscriber")?;
        let poses_svc = ipc::poses_service(&node)?;
        let poses = poses_svc.subscriber_builder().create().or_ipc("poses subscriber")?;
        let mut cloud_subs = Vec::new();
        let mut feature_subs = Vec::new();
        for id in 0..self.agents {
            let svc = ipc::cloud_service(&node, id)?;
            let sub = svc.subscriber_builder().create().or_ipc("cloud subscriber")?;
            cloud_subs.push((id, svc, sub));
            let svc = ipc::features_service(&node, id)?;
            let sub = svc.subscriber_builder().create().or_ipc("features subscriber")?;
            feature_subs.push((id, svc, sub));
        }
        catch_signals();
        let mut out = Outcome::default();
        let mut sup = Supervisor::start(&fleet, Some(&self.log_dir))?;
        let mut usage = Usage::new(self.warm_up_s);
        let mut sampled: Option<Instant> = None;
        let mut done_at: Option<Instant> = None;
        let started = Instant::now();
        out.started_ns = fastreg_messages::now_ns();
        let mut kills = self.kills.clone();
        kills.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut kills = kills.into_iter().peekable();
        while !stop_requested() {
            let now_s = started.elapsed().as_secs_f64();
            for name in sup.poll()? {
                out.restarted.push((name, now_s));
            }
            if let Some((name, at)) = kills.peek()
                && now_s >= *at
            {
                if let Some(pid) = sup.pid(name) {
                    // SAFETY: kill(2) on a child of ours.
                    unsafe {
                        libc::kill(pid as libc::pid_t, libc::SIGKILL);
                    }
                    out.killed.push((format!("{name} (pid {pid})"), now_s));
                }
                kills.next();
            }
            for (id, _, sub) in &cloud_subs {
                while let Ok(Some(s)) = sub.receive() {
                    let seq = s.user_header().seq;
                    out.published
                        .insert((*id, seq), s.user_header().stamps_ns[fastreg_messages::Stage::Sensor as usize]);
                    if s.user_header().has_gt == 1
                        && let Some(p) = fastreg_messages::pose_of(&s.user_header().gt_world_from_sensor)
                    {
                        out.world.insert((*id, seq), p);
                    }
                    if self.keep_clouds {
                        out.clouds
                            .insert((*id, seq), s.payload().iter().map(|p| [p.x, p.y, p.z, p.intensity]).collect());
                        // the last eight frames only (a global's estimate arrives a few frames late)
                        out.clouds.retain(|&(_, s), _| s + 8 > seq);
                    }
                }
            }
            for (id, _, sub) in &feature_subs {
                while let Ok(Some(s)) = sub.receive() {
                    out.encoded.insert((*id, s.user_header().seq));
                }
            }
            while let Ok(Some(s)) = pairs.receive() {
                let m = *s;
                on_pair(&m, &out);
                out.pairs.push(m);
            }
            while let Ok(Some(s)) = poses.receive() {
                out.poses.push(*s);
            }
            if sampled.is_none_or(|t| t.elapsed() > Duration::from_millis(250)) {
                sampled = Some(Instant::now());
                for name in PROCESSES {
                    if let Some(pid) = sup.pid(name) {
                        usage.sample(name, pid);
                    }
                }
            }
            if let Some(name) = PROCESSES.iter().find(|n| sup.failed(n).is_some()) {
                out.failed = Some(format!("{name} ({})", sup.failed(name).unwrap_or("?")));
                break;
            }
            if done_at.is_none() && sup.finished("ingest") {
                done_at = Some(Instant::now());
            }
            if done_at.is_some_and(|t| t.elapsed() > Duration::from_secs_f64(self.drain_s)) {
                break;
            }
            if started.elapsed() > Duration::from_secs_f64(self.timeout_s) {
                out.timed_out = !self.soak;
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        for name in PROCESSES {
            if let Some(pid) = sup.pid(name) {
                usage.sample(name, pid);
            }
        }
        sup.stop(Duration::from_secs(3));
        out.restarts = sup.restarts().into_iter().filter(|r| r.1 > 0).collect();
        out.usage = Some(usage);
        drop(sup);
        drop((cloud_subs, feature_subs));
        drop((pairs, poses, pairs_svc, poses_svc, node));
        if let Ok(c) = ipc::config() {
            ipc::remove_dead_nodes(&c);
        }
        ipc::remove_leftovers(&self.prefix);
        Ok(out)
    }
}

/// Casts (once) every sweep of the simulated drive that a run of `agents` agents at `rate_hz` for
/// `frames` frames in town `map` streams, into its folder under `cache`; returns the folder.
pub fn cast_drive(
    agents: u32,
    frames: usize,
    rate_hz: f64,
    map: u32,
    seed: u64,
    cache: &std::path::Path,
) -> Result<PathBuf> {
    use clap::Parser;
    let list = (0..agents).map(|i| i.to_string()).collect::<Vec<_>>().join(",");
    let ingest = fastreg_ingest::Args::try_parse_from([
        "ingest",
        "--agents",
        &list,
        "--frames",
        &frames.to_string(),
        "--rate-hz",
        &rate_hz.to_string(),
        "--map",
        &map.to_string(),
        "--seed",
        &seed.to_string(),
        "--vehicles",
        &agents.to_string(),
    ])?;
    fastreg_ingest::precast(&ingest, cache).map_err(|e| e.context(format!("casting town {map}")))
}
