use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

#[derive(Debug, Parser)]
#[command(name = "fastreg", version, about = "Fast and robust registration of partially overlapping point clouds")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print points, bounds and format of point-cloud files (.bin, .pcd, .ply); of a ROS 2 bag
    /// (`.mcap`), its topics and their cloud layouts (`BAG.mcap:TOPIC:INDEX`: one cloud of it);
    /// without files, the CPU and the SIMD level the kernels run on (`FASTREG_SIMD` overrides it).
    Info {
        files: Vec<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Refine a registration with ICP; prints `target_from_source`.
    Icp(IcpArgs),
    /// Convert a PyTorch checkpoint (.pth) to safetensors with the official tensor names.
    Convert { src: PathBuf, dst: PathBuf },
    /// Register SRC to TGT with FastReg; prints `target_from_source`, inliers and per-stage ms.
    Register(RegisterArgs),
    /// Encode one cloud (encoder + self attention) and write keypoints and features as safetensors.
    Features {
        cloud: PathBuf,
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Keypoints per cloud (the paper's 512 up to 2048).
        #[arg(long, default_value_t = fastreg_network::DEFAULT_CENTRES, value_parser = fastreg_network::parse_density)]
        keypoints: fastreg_network::Centres,
        #[arg(long)]
        out: PathBuf,
    },
    /// Time the pipeline's stages on a pair (encode, cached pair, whole pair).
    Bench(BenchArgs),
    /// Generate CODD-layout snippets from the built-in simulator (one HDF5 file per snippet).
    Simulate(SimulateArgs),
    /// The paper's evaluation (Table II) on a CODD-layout split: per-pair records, summary, plots.
    Eval(EvalArgs),
    /// The README's main job: the fleet (ingest, encoder, matcher, fusion processes over iceoryx2) on the
    /// built-in simulated scene with 4 agents and the shipped weights.
    Demo(DemoArgs),
    /// Live latency of a running fleet: p50/p95/p99/max per stage and per agent; `--trace` writes a
    /// Chrome/Perfetto trace.
    Stats(StatsArgs),
    /// Run a fleet description (`deploy/fleet.toml`): start, supervise, restart, stop on Ctrl-C.
    Fleet {
        #[command(subcommand)]
        command: FleetCommand,
    },
    /// Fleet process: lidar ingest (also installed as `fastreg-ingest`).
    #[command(hide = true)]
    Ingest(fastreg_ingest::Args),
    /// Fleet process: feature encoder (`fastreg-encoder`).
    #[command(hide = true)]
    Encoder(fastreg_encoder::Args),
    /// Fleet process: matcher (`fastreg-matcher`).
    #[command(hide = true)]
    Matcher(fastreg_matcher::Args),
    /// Fleet process: pose fusion (`fastreg-fusion`).
    #[command(hide = true)]
    Fusion(fastreg_fusion::Args),
    /// Fleet process: the recorder (`fastreg-recorder`).
    #[command(hide = true)]
    Recorder(fastreg_recorder::Args),
    /// Fleet process: the zenoh link between vehicles (`fastreg-link`).
    #[command(hide = true)]
    Link(fastreg_link::Args),
    /// Make a fleet's link certificates: a CA (reused when DIR has one) and one certificate per vehicle
    /// whose common name is the vehicle's name.
    LinkCerts {
        /// Output folder (`ca.pem`, `ca.key`, `<vehicle>.pem`, `<vehicle>.key`).
        #[arg(long)]
        out: PathBuf,
        /// Vehicle names, comma separated.
        #[arg(long, value_delimiter = ',', required = true)]
        vehicles: Vec<String>,
        /// Validity (days).
        #[arg(long, default_value_t = 365)]
        days: u32,
    },
    /// Train the network on a CODD-layout data set (`DATA/train`, `DATA/val`) with the official recipe.
    Train(TrainArgs),
    /// Average weight files element-wise (stochastic weight averaging over a run's checkpoints); BN
    /// running statistics are averaged too, or re-estimated with `--recalibrate-bn`.
    Average {
        /// Weight files (.safetensors or .pth) with the same tensors.
        #[arg(required = true, num_args = 1..)]
        weights: Vec<PathBuf>,
        /// Output .safetensors.
        #[arg(long)]
        out: PathBuf,
        /// Re-estimate the BN running statistics of the average from training batches of this data
        /// folder (`DATA/train`), as SWA does, instead of averaging them.
        #[arg(long)]
        recalibrate_bn: Option<PathBuf>,
        /// Batches (of 6 pairs) for `--recalibrate-bn`.
        #[arg(long, default_value_t = 100)]
        bn_batches: usize,
    },
    /// Distributions of relative distance, rotation and overlap of a CODD-layout folder's pairs.
    DatasetStats {
        dir: PathBuf,
        /// PNG of the three cumulative distributions (default DIR/stats.png).
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Output folder; files go to `OUT/<split>/m{map}v{vehicles}p{pedestrians}s{seed}.hdf5`.
    #[arg(long)]
    pub out: PathBuf,
    /// train, val, test, or all (the default set: 140 / 30 / 30 snippets).
    #[arg(long, default_value = "all")]
    pub split: String,
    /// Snippets per split (default: 140 train, 30 val, 30 test).
    #[arg(long)]
    pub snippets: Option<usize>,
    /// Towns to cycle through instead of the split's own, for a single split: `25-40`, `3,5,9`.
    /// Towns of the other splits are refused (validation and test towns stay unseen in training).
    #[arg(long)]
    pub towns: Option<String>,
    #[arg(long, default_value_t = 125)]
    pub frames: usize,
    /// Fixed vehicle count (default: Binomial(20, 0.444) + 1 as CODD).
    #[arg(long)]
    pub vehicles: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Range noise σ (m); CODD has none.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Fraction of returns dropped; CODD drops none.
    #[arg(long, default_value_t = 0.0)]
    pub dropout: f64,
    /// Give each vehicle its own lidar: `mix` (VLP-16, HDL-32E, HDL-64E, CODD's 64, OS1-128-like,
    /// equally likely), one name, or a weighted list (`vlp16:2,hdl64e:1`); one lidar in five sits
    /// on a pole (4–6 m), the others on the roof (1.7–2.0 m). Each snippet's assignment is written
    /// beside it (`*.sensors.tsv`). Default: CODD's lidar on every vehicle (the default data set).
    #[arg(long)]
    pub sensors: Option<String>,
    /// Rewrite files that already exist (otherwise they are kept, so an interrupted run resumes).
    #[arg(long)]
    pub overwrite: bool,
    /// Cast sweeps only at the frames FastReg pairs (0, 25, 50, 75, 100): the same pairs ~25× faster
    /// and ~20× smaller files; the other frames hold empty clouds.
    #[arg(long)]
    pub only_pair_frames: bool,
}

/// The pipeline a command runs: its weights, density and pair matching.
#[derive(Debug, Clone, clap::Args)]
pub struct PipelineArgs {
    /// Weights (.safetensors or .pth; default: `FASTREG_WEIGHTS`, else the shipped model beside the
    /// executable, `models/fastreg-sim.safetensors`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Density: keypoints per cloud `K` (the paper's 512 up to 2048, SA2/SA4 by the preset rule) or
    /// the centres of SA2,SA3,SA4 (SA3 = keypoints). The default is 2048 keypoints with SA2 and SA4 as
    /// in the official network.
    #[arg(long, default_value_t = fastreg_network::DEFAULT_CENTRES, value_parser = fastreg_network::parse_density)]
    pub keypoints: fastreg_network::Centres,
    /// Pair matching: `c2f:COARSE:RADIUS:ATTENTION` (coarse to fine, the default) or `dense` (the
    /// official, K² work).
    #[arg(long, default_value_t = fastreg_network::pipeline::DEFAULT_MATCHING, value_parser = parse_matching)]
    pub matching: fastreg_network::pipeline::PairMatching,
}

#[derive(Debug, clap::Args)]
pub struct RegisterArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Refine with point-to-point ICP on the voxelised clouds ("FastReg + ICP").
    #[arg(long)]
    pub icp: bool,
    /// Ground-truth `target_from_source` (file or numbers): prints TE, RE and success.
    #[arg(long)]
    pub gt: Option<String>,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Disable RANSAC's least-squares refit on the inliers (Open3D 0.13 behaviour).
    #[arg(long)]
    pub no_refit: bool,
    #[arg(long)]
    pub json: bool,
    /// Thin the source to fewer laser rings first, as a sparser lidar would see it: `SENSOR:RINGS`
    /// (`hdl64e:16` for a KITTI scan; the lasers are told apart by elevation, the sensor's table).
    #[arg(long)]
    pub thin_source: Option<String>,
    /// The same for the target.
    #[arg(long)]
    pub thin_target: Option<String>,
    /// Write the pair as a recording (MCAP) that Foxglove and rerun open: both voxelised clouds,
    /// the keypoints, the inlier lines, the estimate and its TF (source = agent 1, target = agent 0
    /// = ego), and the ground truth when `--gt` is given; a Foxglove layout goes beside it.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

#[derive(Debug, clap::Subcommand)]
pub enum FleetCommand {
    /// Start every process of FILE and supervise them until Ctrl-C.
    Up {
        file: PathBuf,
        /// Write each process's log to `DIR/<name>.log`.
        #[arg(long)]
        logs: Option<PathBuf>,
        /// Also run a recorder: the fleet's clouds, keypoints, inliers, pair estimates, fused TF tree
        /// and ground truth as a ROS 2 MCAP (Foxglove, rerun), with a Foxglove layout beside it.
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Replay simulated scenes offline through the matcher's pair trackers and schedule (global
    /// registrations in process): right share, precision, and cost of tracking against global.
    Replay(ReplayArgs),
    /// Fit the confidence model on validation towns and print its precision–recall table.
    Calibrate(CalibrateArgs),
    /// The fleet's processes on the simulated test towns, N agents at R Hz for S seconds each: one
    /// table of frames, estimates by status, right and wrong by distance, latency, CPU and memory.
    Bench(FleetBenchArgs),
    /// The fleet on a long simulated drive while a random process (encoder, matcher, fusion or
    /// ingest) is killed with SIGKILL at an interval: restarts, recovery, agents lost, memory, and
    /// what the deployment leaves behind.
    Soak(FleetSoakArgs),
}

#[derive(Debug, clap::Args)]
pub struct FleetSoakArgs {
    #[command(flatten)]
    pub fleet: SimFleetArgs,
    /// Seconds the fleet runs.
    #[arg(long, default_value_t = 600.0)]
    pub seconds: f64,
    /// Seconds between kills.
    #[arg(long, default_value_t = 30.0)]
    pub kill_every_s: f64,
    /// Simulated town (21-24: the test towns).
    #[arg(long, default_value_t = 21)]
    pub town: u32,
}

/// The simulated fleet of `fleet bench` and `fleet soak`.
#[derive(Debug, clap::Args)]
pub struct SimFleetArgs {
    #[arg(long, default_value_t = 8)]
    pub agents: u32,
    #[arg(long, default_value_t = 5.0)]
    pub rate_hz: f64,
    #[arg(long, default_value_t = 3)]
    pub seed: u64,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Folder of cast sweeps, reused between runs (default: `fastreg-sweeps` in the temp folder).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Each agent's GNSS error (1σ per horizontal axis, m): ingest gives every cloud a coarse
    /// position made from the simulator's ground truth, as V2X messages carry one, and the matcher
    /// leaves out pairs it puts clearly beyond range; 0: no GNSS (registration from lidar alone).
    #[arg(long, default_value_t = 2.0)]
    pub gnss_sigma_m: f64,
}

impl SimFleetArgs {
    /// The folder of cast sweeps.
    pub fn cache_dir(&self) -> PathBuf {
        self.cache.clone().unwrap_or_else(|| std::env::temp_dir().join("fastreg-sweeps"))
    }
}

#[derive(Debug, clap::Args)]
pub struct FleetBenchArgs {
    #[command(flatten)]
    pub fleet: SimFleetArgs,
    /// Seconds of sensor time per town.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Simulated towns, one run each (21-24: the test towns).
    #[arg(long, value_delimiter = ',', default_value = "21,22,23,24")]
    pub towns: Vec<u32>,
    /// `ego` or `all`.
    #[arg(long, default_value_t = fastreg_messages::Policy::Ego)]
    pub policy: fastreg_messages::Policy,
    /// Register every pair globally at every frame (the fleet without tracking), for comparison.
    #[arg(long)]
    pub no_tracking: bool,
    /// An option for the matcher process, as `fastreg matcher` takes it (repeatable), to measure a
    /// setting against the default: `--matcher-arg=--globals-per-frame=2`.
    #[arg(long = "matcher-arg", allow_hyphen_values = true)]
    pub matcher_args: Vec<String>,
    /// Write every fused pose with its ground truth here (CSV: town, then the replay's columns:
    /// frame, pair, distance, registrable, status, reason, kind, confidence, error, cost).
    #[arg(long)]
    pub records: Option<std::path::PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct SceneArgs {
    /// Simulated towns (17-20: validation, 21-24: test).
    #[arg(long, value_delimiter = ',', default_value = "17,18,19,20")]
    pub maps: Vec<u32>,
    /// Scene seeds per town.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub seeds: Vec<u64>,
    #[arg(long, default_value_t = 8)]
    pub agents: usize,
    #[arg(long, default_value_t = 50)]
    pub frames: usize,
    #[arg(long, default_value_t = 5.0)]
    pub rate_hz: f64,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// `ego` or `all`.
    #[arg(long, default_value_t = fastreg_messages::Policy::Ego)]
    pub policy: fastreg_messages::Policy,
}

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Also replay with a global registration of every pair at every frame (no tracking), on the
    /// same frames.
    #[arg(long)]
    pub compare_global: bool,
    /// Predict tracks at constant velocity of the pair, without the agents' lidar odometry.
    #[arg(long)]
    pub no_odometry: bool,
    /// A pair whose acquisitions failed waits out its whole backoff, even with the global slot
    /// idle (as the matcher's `--no-idle-retries`).
    #[arg(long)]
    pub no_idle_retries: bool,
    /// Give each agent a GNSS receiver with this 1σ per horizontal axis (m) for the schedule, as
    /// `fleet bench --gnss-sigma-m` gives the fleet; 0: none (the replay's default: lidar alone).
    #[arg(long, default_value_t = 0.0)]
    pub gnss_sigma_m: f64,
    /// Write every pair frame of the tracking replay here (CSV: town, seed, frame, pair, distance,
    /// registrable, status, reason, kind, confidence, error, cost).
    #[arg(long)]
    pub records: Option<PathBuf>,
    /// A confidence model (default: the shipped `models/confidence.json`).
    #[arg(long)]
    pub confidence: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Global samples at every N-th frame.
    #[arg(long, default_value_t = 5)]
    pub every: usize,
    /// Lowest precision the chosen threshold must reach on these samples.
    #[arg(long, default_value_t = 0.995)]
    pub precision: f64,
    /// Write the fitted model here (JSON, the format of `models/confidence.json`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the precision–recall curves (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every sample (evidence and whether it was right) as JSON lines.
    #[arg(long)]
    pub samples: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct StatsArgs {
    /// The deployment's iceoryx2 prefix (default: `FASTREG_IOX2_PREFIX`, else `fastreg_`).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Seconds between tables.
    #[arg(long, default_value_t = 1.0)]
    pub interval_s: f64,
    /// Stop after this many seconds (0: at Ctrl-C).
    #[arg(long, default_value_t = 0.0)]
    pub duration_s: f64,
    /// Write a Chrome/Perfetto trace (JSON) of every message seen.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Only the final table.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Print every fused pose against the direct estimate of the same agent and frame.
    #[arg(long)]
    pub fusion_table: bool,
    /// Frames each agent publishes.
    #[arg(long, default_value_t = 50)]
    pub frames: usize,
    /// Sensor rate (Hz).
    #[arg(long, default_value_t = 5.0)]
    pub rate_hz: f64,
    /// The frame at which the last agent joins.
    #[arg(long, default_value_t = 10)]
    pub late_frame: usize,
    /// Write the bird's-eye map of true and fused trajectories here (default: `trajectories.png` in
    /// the demo's log folder).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// The frame at which agent 2 leaves (0: no agent leaves; with at least 4 agents).
    #[arg(long, default_value_t = 35)]
    pub leave_frame: usize,
    /// Simulated town (21-24: the test towns).
    #[arg(long, default_value_t = 21)]
    pub map: u32,
    #[arg(long, default_value_t = 3)]
    pub seed: u64,
    /// Seconds to keep collecting after ingest finished.
    #[arg(long, default_value_t = 2.0)]
    pub drain_s: f64,
    /// Register every pair globally at every frame (the fleet without tracking), for comparison.
    #[arg(long)]
    pub no_tracking: bool,
    /// Print one line per pair estimate.
    #[arg(long)]
    pub pairs: bool,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 120.0)]
    pub timeout_s: f64,
    /// Agents in the scene (the last one joins late, agent 2 leaves).
    #[arg(long, default_value_t = 4)]
    pub agents: u32,
    /// Matcher policy: `ego` (every agent against agent 0) or `all` (every pair; fusion then has
    /// cycles to reject outliers with).
    #[arg(long, default_value_t = fastreg_messages::Policy::Ego)]
    pub policy: fastreg_messages::Policy,
    /// Write the last fused frame's merged cloud in agent 0's frame (.pcd or .ply).
    #[arg(long)]
    pub merged_cloud: Option<PathBuf>,
    /// Write a Chrome/Perfetto trace (JSON) of the run's messages.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// iceoryx2 prefix of the demo's deployment (default: unique per run), e.g. to watch it with
    /// `fastreg stats --prefix`.
    #[arg(long)]
    pub prefix: Option<String>,
    /// Fault injection: `PROCESS:SECONDS` kills that process with SIGKILL so many seconds in; the
    /// supervisor restarts it.
    #[arg(long)]
    pub kill: Option<String>,
    /// Record the run as a ROS 2 MCAP (clouds, keypoints, inliers, pair estimates, the fused TF tree
    /// and the ground truth) that Foxglove and rerun open; a Foxglove layout goes beside it.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Each agent's GNSS error (1σ per horizontal axis, m): ingest gives every cloud a coarse
    /// position made from the simulator's ground truth, as V2X messages carry one, and the matcher
    /// leaves out pairs it puts clearly beyond range; 0: no GNSS (registration from lidar alone).
    #[arg(long, default_value_t = 2.0)]
    pub gnss_sigma_m: f64,
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A folder with CODD-layout split folders (`train/`, `val/`, `test/`).
    pub data: PathBuf,
    #[arg(long, default_value = "test")]
    pub split: String,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Weights of the variant without attention ("FastReg − Att"), evaluated as a fourth method.
    #[arg(long)]
    pub weights_no_att: Option<PathBuf>,
    /// Also evaluate "fastreg-f16link": the source cloud's keypoints and features sent through the
    /// vehicle link's float16 wire format before matching (a remote agent against the local ego).
    #[arg(long)]
    pub link_f16: bool,
    /// Also evaluate these pair matchings on the same encoded clouds, each as a method
    /// `fastreg@MATCHING` (`dense`, `c2f:COARSE:RADIUS`; comma-separated).
    #[arg(long, value_delimiter = ',', value_parser = parse_matching)]
    pub also_matching: Vec<fastreg_network::pipeline::PairMatching>,
    /// Evaluate this many pairs, evenly spread over the split (0: all).
    #[arg(long, default_value_t = 0)]
    pub max_pairs: usize,
    /// RANSAC seed (results are deterministic for a seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The cross-sensor matrix instead: DATA holds one rendering of the same snippets per sensor
    /// (`DATA/<sensor>/<split>/`, from `fastreg simulate --sensors <sensor>` with the same towns and
    /// seeds), and every pair is registered for every (source sensor, target sensor) of these.
    #[arg(long, value_delimiter = ',')]
    pub cross_sensors: Vec<String>,
    /// Skip the ICP-from-identity baseline.
    #[arg(long)]
    pub no_icp_baseline: bool,
    /// Also measure fleet throughput at 1, 2, 4 and 8 remote agents: features cached per agent versus
    /// recomputed per pair (on the first frame of the split with at least 9 vehicles).
    #[arg(long)]
    pub throughput: bool,
    /// Print the summary and every pair as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the per-pair records as CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Write records, tables and plots (ECDFs, bird's-eye views) into this folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// A folder with `train/` and `val/` CODD-layout snippets (what `fastreg simulate` writes).
    pub data: PathBuf,
    /// Run folder: checkpoint, best/last weights, `log.csv`, `batches.csv`, `curves.png`.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file of training settings (unknown keys refused); flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue from `OUT/checkpoint.safetensors` exactly where it stopped.
    #[arg(long)]
    pub resume: bool,
    /// Start from these weights (ours or official `.pth`) instead of a fresh initialisation.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Attention variant: one-way (official), symmetric, none ("FastReg − Att").
    #[arg(long)]
    pub attention: Option<String>,
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub batch: Option<usize>,
    /// Stop after this many batches in total (resume continues past it).
    #[arg(long)]
    pub max_batches: Option<usize>,
    /// Validation pairs per validation (0: all).
    #[arg(long)]
    pub val_pairs: Option<usize>,
    /// Also validate every N batches (0: only at the end of each epoch).
    #[arg(long, default_value_t = 0)]
    pub val_every: usize,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Only measure training throughput: N batches, then print pairs/s and exit.
    #[arg(long)]
    pub bench: Option<usize>,
    /// Memory (MiB) for voxelised training clouds kept between epochs, so that later epochs skip the
    /// HDF5 decoding (0: none; the clouds are the same either way).
    #[arg(long, default_value_t = 4096)]
    pub cache_mb: usize,
    /// No progress bar (log lines instead).
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Timed repetitions (after one warm-up).
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct IcpArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    /// Initial `target_from_source`: a file, or 12/16 numbers (row-major) in one argument.
    #[arg(long)]
    pub init: Option<String>,
    #[arg(long, value_enum, default_value_t = IcpMethodArg::PointToPoint)]
    pub method: IcpMethodArg,
    /// Voxel size (m) applied to both clouds first; 0 disables.
    #[arg(long, default_value_t = 0.3, value_parser = non_negative_metres)]
    pub voxel: f64,
    /// Correspondence distance (m).
    #[arg(long, default_value_t = 0.5, value_parser = positive_metres)]
    pub max_distance: f64,
    /// Iteration cap. The standalone verb runs to convergence: Open3D's thresholds (changes of 1e-6)
    /// under a cap of 100, since Open3D's cap of 30 stops point-to-point ICP on the real KITTI pair
    /// started 3° off before it converges (it does at 42). The FastReg + ICP pipeline keeps the
    /// official 10 iterations and 1e-4 (semantics §4).
    #[arg(long, default_value_t = 100)]
    pub max_iterations: usize,
    /// Stop when the relative change of fitness is below this (and that of the RMSE below
    /// `--relative-rmse`).
    #[arg(long, default_value_t = 1e-6)]
    pub relative_fitness: f64,
    #[arg(long, default_value_t = 1e-6)]
    pub relative_rmse: f64,
    /// Ground-truth `target_from_source` (file or numbers): prints TE and RE against it.
    #[arg(long)]
    pub gt: Option<String>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum IcpMethodArg {
    PointToPoint,
    PointToPlane,
}

/// A length that may be 0 (a voxel size: 0 switches voxelising off), never negative or NaN.
fn non_negative_metres(v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(x) if x.is_finite() && x >= 0.0 => Ok(x),
        Ok(x) => Err(format!("{x} m: a size must be a finite number ≥ 0")),
        Err(e) => Err(format!("`{v}`: {e}")),
    }
}

/// A distance: finite and > 0.
fn positive_metres(v: &str) -> Result<f64, String> {
    match non_negative_metres(v) {
        Ok(x) if x > 0.0 => Ok(x),
        Ok(x) => Err(format!("{x} m: a distance must be > 0")),
        Err(e) => Err(e),
    }
}

/// A `--matching` value: `dense` or `c2f:COARSE:RADIUS`.
pub fn parse_matching(s: &str) -> Result<fastreg_network::pipeline::PairMatching, String> {
    fastreg_network::pipeline::PairMatching::parse(s)
}
