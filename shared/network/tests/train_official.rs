//! The trainer against the official model: official weights load into the trainable model (what
//! `fastreg train --init` does) and come back unchanged, and a training-mode step on a real KITTI pair
//! with them matches most keypoints (batch statistics instead of running ones, nothing else differs).

use fastreg_network::Network;
use fastreg_network::train::model::{Arch, AttentionMode, LossConfig, PreparedPair, TrainModel};
use fastreg_network::weights::Weights;
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{io, transform};

#[test]
fn official_weights_round_trip_through_the_trainer_and_train_mode_matches_a_real_pair() {
    let Some(dir) = fastreg_testkit::reference_or_skip() else { return };
    let w = Weights::load(dir.join("checkpoints/fastreg-kitti-checkpoint.pth")).expect("official weights");
    let m = TrainModel::<f32>::from_weights(Arch::official(AttentionMode::OneWay), &w).expect("--init");
    let back = m.to_weights();
    for (name, t) in &w.tensors {
        assert_eq!(back.tensors.get(name), Some(t), "{name} changed through the trainer");
    }
    assert_eq!(Network::from_weights(&back).expect("net"), Network::from_weights(&w).expect("net"));

    let real = dir.join("data/real/kitti-ppp");
    let prep = |f: &str| {
        let (mut c, _) = io::read(real.join(f)).expect("scan");
        c.strip_zero_padding();
        let v = voxel_downsample(&c, 0.3).expect("voxels");
        (v.xyz(), v.points.iter().map(|p| p.intensity).collect::<Vec<f32>>())
    };
    let (s, t) = (prep("000005.bin"), prep("000000.bin"));
    let gt = transform::read(&real.join("target_from_source_000005_to_000000.txt")).expect("gt");
    let pair = PreparedPair::new(&m.arch, (&s.0, &s.1), (&t.0, &t.1), &gt, 1.6).expect("pair");
    let out = m.step(&[pair], &LossConfig::default()).expect("correspondences");
    let acc = out.correct as f64 / out.positives as f64;
    assert!(out.loss.is_finite() && out.grads.iter().all(|g| g.is_finite()));
    assert!(acc > 0.3, "official weights in training mode match {acc:.3} of {} keypoints", out.positives);
}
