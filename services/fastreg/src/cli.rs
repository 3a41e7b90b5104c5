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
    /// Print points, bounds and format of point-cloud files (.bin, .pcd, .ply).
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
        #[arg(long)]
        out: PathBuf,
    },
    /// Time the pipeline's stages on a pair (encode, cached pair, whole pair).
    Bench(BenchArgs),
    /// Generate CODD-layout snippets from the built-in simulator (one HDF5 file per snippet).
    Simulate(SimulateArgs),
    /// Train the network on a CODD-layout data set (`DATA/train`, `DATA/val`) with the official recipe.
    Train(TrainArgs),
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
    /// Output folder; files go to OUT/<split>/m{map}v{vehicles}p{pedestrians}s{seed}.hdf5.
    #[arg(long)]
    pub out: PathBuf,
    /// train, val, test, or all (the default set: 140 / 30 / 30 snippets).
    #[arg(long, default_value = "all")]
    pub split: String,
    /// Snippets per split (default: 140 train, 30 val, 30 test).
    #[arg(long)]
    pub snippets: Option<usize>,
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
    /// Rewrite files that already exist (otherwise they are kept, so an interrupted run resumes).
    #[arg(long)]
    pub overwrite: bool,
    /// Cast sweeps only at the frames FastReg pairs (0, 25, 50, 75, 100): the same pairs ~25× faster
    /// and ~20× smaller files; the other frames hold empty clouds.
    #[arg(long)]
    pub only_pair_frames: bool,
}

#[derive(Debug, clap::Args)]
pub struct RegisterArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    /// Weights (.safetensors or .pth); defaults to the shipped `models/fastreg-sim.safetensors`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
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
    /// No progress bar (log lines instead).
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    pub source: PathBuf,
    pub target: PathBuf,
    #[arg(long)]
    pub weights: Option<PathBuf>,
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
    #[arg(long, default_value_t = 0.3)]
    pub voxel: f64,
    /// Correspondence distance (m).
    #[arg(long, default_value_t = 0.5)]
    pub max_distance: f64,
    #[arg(long, default_value_t = 10)]
    pub max_iterations: usize,
    #[arg(long, default_value_t = 1e-4)]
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
