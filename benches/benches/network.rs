//! Network benchmarks per stage and for the whole pair (issue 3's targets on the 2-core machine, for a
//! KITTI scan at 0.3 m: one cloud encoded ≤ 25 ms; attention + matching + RANSAC on cached features
//! ≤ 5 ms; a whole pair from raw scans ≤ 60 ms).
//!
//! Weights: the official KITTI checkpoint when `FASTREG_REFERENCE` is set (the numbers do not depend on
//! the values much, but RANSAC's iteration count does), else freshly initialised ones.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use fastreg_benches::scan;
use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::weights::init_official;
use fastreg_network::{FastReg, Network};
use fastreg_testkit::reference_dir;

fn benches(c: &mut Criterion) {
    let net = reference_dir()
        .and_then(|d| Network::load(d.join("checkpoints/fastreg-kitti-checkpoint.pth")).ok())
        .unwrap_or_else(|| Network::from_weights(&init_official(0)).expect("weights"));
    let fr = FastReg::new(net, FastRegConfig::default());
    let (raw_s, raw_t) = (scan(5), scan(0));
    let (vs, vt) = (fr.prepare(&raw_s).expect("prepare"), fr.prepare(&raw_t).expect("prepare"));
    let (xyz, inten): (Vec<[f32; 3]>, Vec<f32>) = vs.points.iter().map(|p| (p.xyz(), p.intensity)).unzip();
    let enc = fr.net.encode(&xyz, &inten).expect("encode");
    let (es, et) = (fr.encode(&vs).expect("encode"), fr.encode(&vt).expect("encode"));
    eprintln!("source {} voxels, target {} voxels", vs.len(), vt.len());

    c.bench_function("encoder_one_cloud", |b| b.iter(|| fr.net.encode(black_box(&xyz), &inten).expect("encode")));
    c.bench_function("self_attention_one_cloud", |b| {
        b.iter(|| fr.net.self_attention(black_box(&enc.keypoints), &enc.features))
    });
    c.bench_function("cross_attention", |b| b.iter(|| fr.net.cross_attention(black_box(&es.features), &et.features)));
    c.bench_function("pair_from_cached_features", |b| {
        b.iter(|| fr.register_encoded(black_box(&es), &et).expect("pair"))
    });
    c.bench_function("pair_from_raw_scans", |b| {
        b.iter(|| fr.register(black_box(&raw_s), &raw_t, false).expect("pair"))
    });
}

criterion_group! {
    name = network;
    config = Criterion::default().sample_size(15).measurement_time(std::time::Duration::from_secs(5));
    targets = benches
}
criterion_main!(network);
