//! Tracking's costs on two consecutive real scans (KITTI 000000 and 000005 from the reference
//! folder, else the synthetic street), voxelised at the fleet's 0.3 m:
//!
//! - the nearest query of ICP on the target: the uniform grid that tracking uses against the k-d
//!   tree, exact and any-of-equals, at the radii of the refinement stages, alternating round by
//!   round (medians and ratios);
//! - one odometry step, one tracked pair frame and the full three-stage refinement of a global
//!   estimate, each from the true pose (KITTI's) perturbed by 0.4 m and 1° as a prediction is off.
//!
//! `cargo bench -p fastreg-benches --bench tracking`; prints the CPU with the figures.

use std::hint::black_box;
use std::time::Instant;

use fastreg_benches::scan;
use fastreg_registration::search::BallGrid;
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{AnyNearest, KdIndex, NearestSearch, Pose};
use fastreg_tracking::cloud::{CloudConfig, GRID_CELL};
use fastreg_tracking::{RefineConfig, TrackCloud, refine};

const ROUNDS: usize = 15;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Nanoseconds per query of `search` over `queries` within `r`.
fn per_query(search: &impl NearestSearch, queries: &[[f32; 3]], r: f32) -> f64 {
    let t = Instant::now();
    let mut hits = 0usize;
    for q in queries {
        hits += usize::from(search.nearest_within(*q, r * r).is_some());
    }
    black_box(hits);
    t.elapsed().as_secs_f64() * 1e9 / queries.len() as f64
}

fn cpu() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).unwrap_or("?");
    let flags = info.lines().find(|l| l.starts_with("flags")).unwrap_or("");
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    format!("{} (avx512f {}, avx2 {}, fma {})", model.trim(), has("avx512f"), has("avx2"), has("fma"))
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    println!("cpu: {}", cpu());
    let cfg = CloudConfig::default();
    let voxels = |i| voxel_downsample(&scan(i), 0.3).expect("voxel");
    let source = TrackCloud::new(&voxels(5), &cfg).expect("source");
    let target = TrackCloud::new(&voxels(0), &cfg).expect("target");
    println!(
        "source sample {} (structure {}), target {} voxels",
        source.sample.len(),
        source.structure.len(),
        target.points().len()
    );
    let pts = target.points();
    let kd = KdIndex::new(pts);
    let grid = BallGrid::new(pts, GRID_CELL).expect("grid");
    // the sample under a prior half a metre off, as ICP's first queries see it
    let queries: Vec<[f32; 3]> = source.sample.iter().map(|p| [p[0] + 0.4, p[1] - 0.3, p[2]]).collect();
    println!("\nnearest within r, ns per query (median of {ROUNDS} alternating rounds):");
    println!("{:>6} {:>10} {:>10} {:>10} {:>12}", "r m", "grid", "tree any", "tree exact", "tree / grid");
    for r in [0.5f32, 1.5, 3.0] {
        let (mut g, mut a, mut e) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..ROUNDS {
            g.push(per_query(&grid, &queries, r));
            a.push(per_query(&AnyNearest(&kd), &queries, r));
            e.push(per_query(&kd, &queries, r));
        }
        let (g, a, e) = (median(&mut g), median(&mut a), median(&mut e));
        println!("{r:>6.1} {g:>10.0} {a:>10.0} {e:>10.0} {:>12.2}", a / g);
    }
    // the true target_from_source of the real pair, or the identity for the synthetic street
    let truth = fastreg_testkit::reference_dir()
        .and_then(|d| {
            std::fs::read_to_string(d.join("data/real/kitti-ppp/target_from_source_000005_to_000000.txt")).ok()
        })
        .and_then(|t| {
            let v: Vec<f64> = t.split_whitespace().filter_map(|x| x.parse().ok()).collect();
            (v.len() >= 12).then(|| {
                let r = nalgebra::Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
                let q = nalgebra::UnitQuaternion::from_matrix(&r);
                Pose::from_parts(nalgebra::Translation3::new(v[3], v[7], v[11]), q)
            })
        })
        .unwrap_or_else(Pose::identity);
    let prior = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(0.3, -0.25, 0.05),
        nalgebra::Vector3::new(0.0, 0.0, 1f64.to_radians()),
    ) * truth;
    let time = |cfg: &RefineConfig| {
        let mut v: Vec<f64> = (0..ROUNDS)
            .map(|_| {
                let t = Instant::now();
                black_box(refine(&source, &target, &prior, cfg).expect("refine"));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        median(&mut v)
    };
    let odometry = fastreg_tracking::OdometryConfig::default().refine;
    let pair = fastreg_tracking::PairConfig::default();
    println!("\nrefinement, ms (median of {ROUNDS}):");
    println!("  odometry step  {:?}: {:.2}", odometry.stages, time(&odometry));
    println!("  tracked pair   {:?}: {:.2}", pair.refine_odometry.stages, time(&pair.refine_odometry));
    println!("  global verify  {:?}: {:.2}", pair.refine.stages, time(&pair.refine));
}
