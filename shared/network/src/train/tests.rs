//! Whole-model checks: the analytic gradient of the batch loss against central differences, and a
//! short training run that must learn.

use fastreg_registration::Pose;
use fastreg_registration::rng::SplitMix;
use fastreg_registration::transform::from_translation_rotvec;

use super::adam::Adam;
use super::model::{Arch, AttentionMode, LossConfig, PreparedPair, TrainModel};

/// A small structured scene (ground, walls, poles; intensity varies with the surface) seen from two
/// poses 6 m apart: each view keeps the points within 14 m and is expressed in its own frame.
/// Source positions and intensities, target positions and intensities, `target_from_source`.
type Views = (Vec<[f32; 3]>, Vec<f32>, Vec<[f32; 3]>, Vec<f32>, Pose);

pub(crate) fn synthetic_pair(seed: u64, n: usize) -> Views {
    let mut r = SplitMix::new(seed);
    let mut scene: Vec<([f64; 3], f32)> = Vec::new();
    let walls: Vec<([f64; 2], f64, f64)> = (0..6)
        .map(|_| {
            ([r.unit() * 30.0 - 15.0, r.unit() * 30.0 - 15.0], r.unit() * std::f64::consts::PI, 3.0 + r.unit() * 5.0)
        })
        .collect();
    let poles: Vec<[f64; 2]> = (0..8).map(|_| [r.unit() * 30.0 - 15.0, r.unit() * 30.0 - 15.0]).collect();
    while scene.len() < 4 * n {
        let kind = r.below(10);
        if kind < 4 {
            scene.push(([r.unit() * 34.0 - 17.0, r.unit() * 34.0 - 17.0, 0.0], 0.2));
        } else if kind < 8 {
            let (c, a, len) = walls[r.below(walls.len())];
            let s = r.unit() * len;
            scene.push(([c[0] + a.cos() * s, c[1] + a.sin() * s, r.unit() * 3.0], 0.5 + 0.1 * (s as f32).sin()));
        } else {
            let p = poles[r.below(poles.len())];
            let t = r.unit() * std::f64::consts::TAU;
            scene.push(([p[0] + 0.2 * t.cos(), p[1] + 0.2 * t.sin(), r.unit() * 4.0], 0.9));
        }
    }
    let world_from_a = from_translation_rotvec([-3.0, 0.0, 1.5], [0.0, 0.0, 0.1 * r.normal()]);
    let world_from_b = from_translation_rotvec([3.0, 1.0, 1.5], [0.0, 0.0, 0.3 + 0.1 * r.normal()]);
    let view = |world_from_v: &Pose| {
        let v_from_world = world_from_v.inverse();
        let mut xyz = Vec::new();
        let mut inten = Vec::new();
        for (p, i) in &scene {
            let q = v_from_world * nalgebra::Point3::new(p[0], p[1], p[2]);
            if q.coords.xy().norm() < 14.0 && xyz.len() < n {
                xyz.push([q.x as f32, q.y as f32, q.z as f32]);
                inten.push(*i);
            }
        }
        (xyz, inten)
    };
    let (xa, ia) = view(&world_from_a);
    let (xb, ib) = view(&world_from_b);
    (xa, ia, xb, ib, world_from_b.inverse() * world_from_a)
}

fn pair(arch: &Arch, seed: u64, n: usize) -> PreparedPair {
    let (xa, ia, xb, ib, t) = synthetic_pair(seed, n);
    PreparedPair::new(arch, (&xa, &ia), (&xb, &ib), &t, 1.6).expect("synthetic pair")
}

fn check_whole_model(attention: AttentionMode) {
    let arch = Arch::tiny(attention);
    let model = TrainModel::<f64>::init(arch.clone(), 3).expect("init");
    let batch = vec![pair(&arch, 1, 300), pair(&arch, 2, 300)];
    let cfg = LossConfig { temperature: 0.1, ..Default::default() };
    let out = model.step(&batch, &cfg).expect("correspondences");
    assert!(out.positives > 0);
    let mut r = SplitMix::new(9);
    let h = 1e-6;
    let (mut worst, mut checked) = (0f64, 0);
    // every slot's first and last entries (a first conv layer's last one is in its feature part, which
    // deeper SA levels compute per point) and a random sample of the rest
    let mut idx: Vec<usize> = model.slots.iter().flat_map(|s| s.offset..s.offset + s.len.min(2)).collect();
    idx.extend(model.slots.iter().filter(|s| s.len > 2).map(|s| s.offset + s.len - 1));
    idx.extend((0..150).map(|_| r.below(model.params.len())));
    for i in idx {
        let mut m = model.clone();
        m.params[i] += h;
        let up = m.step(&batch, &cfg).expect("step").loss;
        m.params[i] -= 2.0 * h;
        let down = m.step(&batch, &cfg).expect("step").loss;
        let num = (up - down) / (2.0 * h);
        let g = out.grads[i];
        let scale = num.abs().max(g.abs());
        if scale > 1e-8 {
            worst = worst.max((num - g).abs() / scale);
            checked += 1;
        }
    }
    assert!(checked > 50, "only {checked} parameters had a gradient");
    assert!(worst < 1e-4, "{attention:?}: worst relative gradient error {worst:e} over {checked} parameters");
}

#[test]
fn whole_model_gradient_matches_finite_differences() {
    check_whole_model(AttentionMode::OneWay);
}

#[test]
fn whole_model_gradient_symmetric_and_without_attention() {
    check_whole_model(AttentionMode::Symmetric);
    check_whole_model(AttentionMode::None);
}

#[test]
fn every_trainable_tensor_receives_gradient() {
    let arch = Arch::tiny(AttentionMode::Symmetric);
    let model = TrainModel::<f64>::init(arch.clone(), 5).expect("init");
    let out = model.step(&[pair(&arch, 4, 300)], &LossConfig::default()).expect("correspondences");
    for s in &model.slots {
        let n = out.grads[s.offset..s.offset + s.len].iter().filter(|g| g.abs() > 0.0).count();
        assert!(n > 0, "{} gets no gradient", s.name);
    }
}

#[test]
fn batch_without_correspondences_is_skipped() {
    let arch = Arch::tiny(AttentionMode::OneWay);
    let model = TrainModel::<f32>::init(arch.clone(), 5).expect("init");
    let (xa, ia, xb, ib, _) = synthetic_pair(4, 300);
    let far = from_translation_rotvec([500.0, 0.0, 0.0], [0.0; 3]);
    let p = PreparedPair::new(&arch, (&xa, &ia), (&xb, &ib), &far, 1.6).expect("pair");
    assert_eq!(p.positives(), 0);
    assert!(model.step(&[p], &LossConfig::default()).is_none());
}

#[test]
fn forward_stats_is_the_forward_half_of_step() {
    let arch = Arch::tiny(AttentionMode::OneWay);
    let model = TrainModel::<f32>::init(arch.clone(), 8).expect("init");
    let batch = vec![pair(&arch, 9, 300), pair(&arch, 10, 300)];
    let full = model.step(&batch, &LossConfig::default()).expect("step");
    let fwd = model.forward_stats(&batch, &LossConfig::default()).expect("forward");
    assert!(fwd.grads.is_empty() && !full.grads.is_empty());
    assert_eq!((fwd.loss, fwd.positives, fwd.correct), (full.loss, full.positives, full.correct));
    assert_eq!(fwd.stats, full.stats);
}

#[test]
fn weights_round_trip_and_running_stats_follow_pytorch() {
    let arch = Arch::tiny(AttentionMode::OneWay);
    let mut model = TrainModel::<f32>::init(arch.clone(), 6).expect("init");
    let out = model.step(&[pair(&arch, 7, 300)], &LossConfig::default()).expect("step");
    model.apply_stats(&out.stats, 0.1);
    let w = model.to_weights();
    let back = TrainModel::<f32>::from_weights(arch, &w).expect("reload");
    assert_eq!(back.params, model.params);
    assert_eq!(back.stats, model.stats);
    // conv1 runs twice per step (sources, targets): two updates, as num_batches_tracked in semantics §7
    assert_eq!(model.stats["gnn.conv1.bn"].batches, 2);
    assert_eq!(model.stats["gnn.conv2.bn"].batches, 1);
    let b = out.stats.iter().find(|s| s.prefix == "enc.fp1.mlp.layer0.bn.bn").expect("fp stats");
    let st = &model.stats["enc.fp1.mlp.layer0.bn.bn"];
    let expect = 0.9 + 0.1 * b.var[0] * b.count / (b.count - 1.0);
    assert!((f64::from(st.var[0]) - expect).abs() < 1e-5);
}

/// 200 Adam steps on a small generated set: the loss falls and the match accuracy rises.
#[test]
fn training_200_steps_learns() {
    let arch = Arch::tiny(AttentionMode::OneWay);
    let mut model = TrainModel::<f32>::init(arch.clone(), 11).expect("init");
    let set: Vec<PreparedPair> = (0..8).map(|s| pair(&arch, 100 + s, 400)).collect();
    let cfg = LossConfig { temperature: 0.05, ..Default::default() };
    let mut adam = Adam::new(model.params.len(), 0.9, 0.999, 1e-4);
    let mut hist = Vec::new();
    for step in 0..200 {
        let batch = [set[(2 * step) % 8].clone(), set[(2 * step + 1) % 8].clone()];
        let out = model.step(&batch, &cfg).expect("correspondences");
        assert!(out.loss.is_finite());
        let mut params = std::mem::take(&mut model.params);
        adam.step(&mut params, &out.grads, 0.01);
        model.params = params;
        model.apply_stats(&out.stats, 0.1);
        hist.push((out.loss, out.correct as f64 / out.positives as f64));
    }
    let mean = |s: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| s.iter().map(f).sum::<f64>() / s.len() as f64;
    let (first, last) = (&hist[..20], &hist[180..]);
    let (l0, l1) = (mean(first, |h| h.0), mean(last, |h| h.0));
    let (a0, a1) = (mean(first, |h| h.1), mean(last, |h| h.1));
    assert!(l1 < l0 - 0.05, "loss {l0:.3} → {l1:.3}");
    assert!(a1 > a0 + 0.1, "match accuracy {a0:.3} → {a1:.3}");
}
