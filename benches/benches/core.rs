//! Registration-core benchmarks at the sizes the paper's pipeline uses (issue 2's targets on the
//! 2-core machine: FPS ≤ 10 ms, RANSAC ≤ 5 ms, voxel ≤ 10 ms).

use criterion::{Criterion, criterion_group, criterion_main};
use fastreg_benches::scan;
use fastreg_registration::KdIndex;
use fastreg_registration::fps::farthest_point_sampling;
use fastreg_registration::icp::{IcpConfig, icp};
use fastreg_registration::ransac::{RansacConfig, ransac};
use fastreg_registration::rng::SplitMix;
use fastreg_registration::search::ball_query;
use fastreg_registration::transform::{apply_f32, from_translation_rotvec, to_f32_rows};
use fastreg_registration::voxel::voxel_downsample;
use std::hint::black_box;

fn benches(c: &mut Criterion) {
    let raw = scan(0);
    let vox = voxel_downsample(&raw, 0.3).expect("voxel");
    let xyz = vox.xyz();
    eprintln!("input: {} raw points, {} voxels", raw.len(), vox.len());

    c.bench_function(&format!("voxel_0.3m_{}k", raw.len() / 1000), |b| {
        b.iter(|| voxel_downsample(black_box(&raw), 0.3).expect("voxel"))
    });

    // FPS 30k → 6000 on a finer voxel grid of the same scan.
    let fine = voxel_downsample(&raw, 0.12).expect("voxel").xyz();
    let fine: Vec<[f32; 3]> = fine.into_iter().take(30_000).collect();
    c.bench_function(&format!("fps_{}k_to_6000", fine.len() / 1000), |b| {
        b.iter(|| farthest_point_sampling(black_box(&fine), 6000))
    });

    let centres_idx = farthest_point_sampling(&xyz, 6000);
    let centres: Vec<[f32; 3]> = centres_idx.iter().map(|&i| xyz[i as usize]).collect();
    let index = KdIndex::new(&xyz);
    c.bench_function("ball_query_6000x48_r1.6", |b| b.iter(|| ball_query(&index, black_box(&centres), 1.6, 48)));

    // RANSAC: 512 correspondences, 70 % outliers.
    let mut r = SplitMix::new(3);
    let gt = from_translation_rotvec([5.0, -2.0, 0.1], [0.0, 0.0, 0.4]);
    let m = to_f32_rows(&gt);
    let src: Vec<[f32; 3]> =
        (0..512).map(|_| [r.unit() * 80.0 - 40.0, r.unit() * 80.0 - 40.0, r.unit() * 4.0].map(|v| v as f32)).collect();
    let tgt: Vec<[f32; 3]> = src
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if i % 10 < 7 {
                [r.unit() * 80.0 - 40.0, r.unit() * 80.0 - 40.0, r.unit() * 4.0].map(|v| v as f32)
            } else {
                let q = apply_f32(&m, *p);
                [q[0] + 0.05 * r.normal() as f32, q[1] + 0.05 * r.normal() as f32, q[2]]
            }
        })
        .collect();
    let cfg = RansacConfig::default();
    c.bench_function("ransac_512_70pct_outliers", |b| b.iter(|| ransac(black_box(&src), &tgt, &cfg).expect("ransac")));

    // ICP: two ~30k-point clouds (consecutive scans at 0.12 m), 10 point-to-point iterations.
    let a: Vec<[f32; 3]> = voxel_downsample(&scan(5), 0.12).expect("voxel").xyz().into_iter().take(30_000).collect();
    let tindex = KdIndex::new(&fine);
    let init = from_translation_rotvec([3.5, 0.0, 0.0], [0.0; 3]);
    let icfg = IcpConfig { relative_rmse: 0.0, relative_fitness: 0.0, ..Default::default() };
    c.bench_function("icp_p2p_30k_10iter", |b| b.iter(|| icp(black_box(&a), &tindex, &init, &icfg).expect("icp")));
}

criterion_group! {
    name = core;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = benches
}
criterion_main!(core);
