//! The trainable FastReg network: the forward pass in training mode (BatchNorm on batch statistics,
//! semantics §1-2) and its backward pass, over a batch of pairs, built from [`super::ops`].
//!
//! Layout of a batch: cloud `2b` is pair b's source, `2b + 1` its target (semantics §1 "Input"). BatchNorm
//! pools every cloud of the batch (SA/FP: all grouped rows, duplicates counted by multiplicity); the
//! self-attention conv runs once over the sources and once over the targets (two BN batches, running
//! stats updated twice); the cross conv runs over all nodes, cloud-0 nodes aggregating 0 (semantics §2).

use crate::names;
use std::collections::{BTreeMap, HashMap};

use fastreg_registration::Pose;
use fastreg_registration::fps::farthest_point_sampling;
use fastreg_registration::rng::SplitMix;
use fastreg_registration::search::ball_query_points;
use rayon::prelude::*;

use super::ops::{
    BnCache, BnStats, ROW_CHUNK, Real, batchnorm_train, batchnorm_train_act, batchnorm_train_act_backward,
    batchnorm_train_backward, gate_max, gate_max_backward, l2_normalise, l2_normalise_backward, linear,
    linear_backward, match_loss,
};
use super::stack;
use crate::attention::{Edges, cosine_knn_k, spatial_knn_graph_k};
use crate::encoder::three_nn;
pub use crate::model::AttentionMode;
use crate::weights::{FP_CHANNELS, SA_LAYERS, Tensor, TensorData, Weights};
use crate::{Error, Result};

/// One SA layer's shape.
#[derive(Clone, Debug, PartialEq)]
pub struct SaSpec {
    pub npoint: usize,
    pub radius: f32,
    pub nsample: usize,
    /// Conv channels including the 3 relative-xyz inputs.
    pub channels: Vec<usize>,
}

/// A trainable architecture: the official one, or a smaller one of the same form (tests).
#[derive(Clone, Debug, PartialEq)]
pub struct Arch {
    pub sa: Vec<SaSpec>,
    /// FP channels `[c4 + D, hidden, D]`.
    pub fp: [usize; 3],
    /// Neighbours in both attention graphs.
    pub k: usize,
    pub attention: AttentionMode,
}

impl Arch {
    /// Spec §1-2: 4 SA + FP, 512 keypoints × 128, k = 32.
    pub fn official(attention: AttentionMode) -> Self {
        Self {
            sa: SA_LAYERS
                .iter()
                .map(|(npoint, radius, nsample, ch)| SaSpec {
                    npoint: *npoint,
                    radius: *radius,
                    nsample: *nsample,
                    channels: ch.to_vec(),
                })
                .collect(),
            fp: FP_CHANNELS,
            k: crate::attention::K,
            attention,
        }
    }

    /// A small network of the same form (64 → 32 → 16 → 8 points, 16-d features) for tests.
    pub fn tiny(attention: AttentionMode) -> Self {
        let sa = |npoint, radius, nsample, ch: &[usize]| SaSpec { npoint, radius, nsample, channels: ch.to_vec() };
        Self {
            sa: vec![
                sa(64, 1.6, 12, &[4, 8, 16]),
                sa(32, 3.2, 8, &[19, 16]),
                sa(16, 6.4, 8, &[19, 16]),
                sa(8, 10.0, 8, &[19, 24]),
            ],
            fp: [40, 24, 16],
            k: 4,
            attention,
        }
    }

    pub fn dim(&self) -> usize {
        self.fp[2]
    }
    pub fn keypoints(&self) -> usize {
        self.sa[2].npoint
    }

    /// Checks that the channel lists chain (each SA input is 3 + the previous output; FP fits SA3/SA4).
    pub fn validate(&self) -> Result<()> {
        let bad = |w: String| Err(Error::Input(format!("architecture: {w}")));
        if self.sa.len() != 4 {
            return bad(format!("{} SA layers, expected 4", self.sa.len()));
        }
        let mut cin = 1;
        for (l, s) in self.sa.iter().enumerate() {
            if s.channels.len() < 2 || s.channels[0] != 3 + cin {
                return bad(format!("SA{} channels {:?} do not take 3 + {cin} inputs", l + 1, s.channels));
            }
            cin = s.channels[s.channels.len() - 1];
        }
        let c3 = self.sa[2].channels[self.sa[2].channels.len() - 1];
        if self.fp[0] != cin + c3 || self.fp[2] != c3 {
            return bad(format!("FP channels {:?} do not fit SA4 {cin} and SA3 {c3}", self.fp));
        }
        if self.k == 0 || self.k >= self.keypoints() {
            return bad(format!("k = {} with {} keypoints", self.k, self.keypoints()));
        }
        Ok(())
    }

    fn sa_prefix(l: usize, k: usize) -> String {
        names::sa_layer(l, k)
    }
    fn fp_prefix(k: usize) -> String {
        names::fp_layer(k)
    }

    /// Trainable tensors (official names and shapes) and BatchNorm prefixes with their widths.
    fn layout(&self) -> (Vec<NamedShape>, Vec<(String, usize)>) {
        let (mut p, mut bn) = (Vec::new(), Vec::new());
        for (layer, cin, cout) in names::encoder_layers(self.sa.iter().map(|s| &s.channels[..]), &self.fp) {
            p.push((names::conv_weight(&layer), vec![cout, cin, 1, 1]));
            let b = names::conv_bn(&layer);
            p.extend(names::AFFINE.map(|a| (names::part(&b, a), vec![cout])));
            bn.push((b, cout));
        }
        let d = self.dim();
        for c in 1..=2 {
            let conv = names::cgconv(c);
            for lin in names::CGCONV_LINEARS {
                let lin = names::part(&conv, lin);
                p.push((names::part(&lin, names::AFFINE[0]), vec![d, 2 * d]));
                p.push((names::part(&lin, names::AFFINE[1]), vec![d]));
            }
            let b = names::cgconv_bn(&conv);
            p.extend(names::AFFINE.map(|a| (names::part(&b, a), vec![d])));
            bn.push((b, d));
        }
        (p, bn)
    }
}

/// A tensor name and its shape.
type NamedShape = (String, Vec<usize>);

/// Running BatchNorm statistics (PyTorch semantics: unbiased variance, momentum 0.1).
#[derive(Clone, Debug, PartialEq)]
pub struct RunningStats {
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
    pub batches: i64,
}

/// One trainable tensor's place in the flat parameter vector.
#[derive(Clone, Debug, PartialEq)]
pub struct Slot {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub len: usize,
}

/// Parameters as one flat vector (what Adam updates) plus the BatchNorm running statistics.
#[derive(Clone, Debug)]
pub struct TrainModel<T> {
    pub arch: Arch,
    pub params: Vec<T>,
    pub slots: Vec<Slot>,
    index: HashMap<String, usize>,
    pub stats: BTreeMap<String, RunningStats>,
}

/// A BN layer's batch statistics from one forward pass, to fold into the running statistics.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchStats {
    pub prefix: String,
    pub mean: Vec<f64>,
    /// Biased batch variance and the batch's row count (PyTorch stores `var · n/(n−1)`).
    pub var: Vec<f64>,
    pub count: f64,
}

impl<T: Real> TrainModel<T> {
    /// The official initialisation (semantics §1-2): conv Kaiming-normal (fan-in), BN γ = 1, β = 0; CGConv
    /// linears U(±1/√fan_in); running mean 0, variance 1.
    pub fn init(arch: Arch, seed: u64) -> Result<Self> {
        arch.validate()?;
        let mut rng = SplitMix::new(seed);
        let (layout, bns) = arch.layout();
        let mut m = Self::empty(arch, &layout, &bns);
        for s in m.slots.clone() {
            let v = &mut m.params[s.offset..s.offset + s.len];
            if s.name.ends_with("conv.weight") {
                let std = (2.0 / s.shape[1] as f64).sqrt();
                v.iter_mut().for_each(|x| *x = T::cast(rng.normal() * std));
            } else if s.name.contains(".lin_") {
                let bound = 1.0 / (s.shape.get(1).copied().unwrap_or(2 * m.arch.dim()) as f64).sqrt();
                let bound = if s.name.ends_with("bias") { 1.0 / (2.0 * m.arch.dim() as f64).sqrt() } else { bound };
                v.iter_mut().for_each(|x| *x = T::cast((rng.unit() * 2.0 - 1.0) * bound));
            } else if s.name.ends_with(".weight") {
                v.iter_mut().for_each(|x| *x = T::one());
            }
        }
        Ok(m)
    }

    fn empty(arch: Arch, layout: &[NamedShape], bns: &[(String, usize)]) -> Self {
        let mut slots = Vec::new();
        let mut offset = 0;
        for (name, shape) in layout {
            let len = shape.iter().product();
            slots.push(Slot { name: name.clone(), shape: shape.clone(), offset, len });
            offset += len;
        }
        let index = slots.iter().enumerate().map(|(i, s)| (s.name.clone(), i)).collect();
        let stats = bns
            .iter()
            .map(|(p, c)| (p.clone(), RunningStats { mean: vec![0.0; *c], var: vec![1.0; *c], batches: 0 }))
            .collect();
        Self { arch, params: vec![T::zero(); offset], slots, index, stats }
    }

    /// Starts from named weights (ours or the official ones): every trainable tensor and running
    /// statistic must be present with its shape.
    pub fn from_weights(arch: Arch, w: &Weights) -> Result<Self> {
        arch.validate()?;
        let (layout, bns) = arch.layout();
        let mut m = Self::empty(arch, &layout, &bns);
        for s in m.slots.clone() {
            let v = w.get(&s.name, &s.shape)?;
            for (p, x) in m.params[s.offset..s.offset + s.len].iter_mut().zip(v) {
                *p = T::cast(f64::from(*x));
            }
        }
        for (prefix, st) in m.stats.iter_mut() {
            let c = st.mean.len();
            st.mean = w.get(&names::part(prefix, names::RUNNING[0]), &[c])?.to_vec();
            st.var = w.get(&names::part(prefix, names::RUNNING[1]), &[c])?.to_vec();
            st.batches = w
                .tensors
                .get(&names::part(prefix, names::BATCHES_TRACKED))
                .and_then(|t| t.as_i64())
                .and_then(|v| v.first().copied())
                .unwrap_or(0);
        }
        Ok(m)
    }

    /// Official-named weights (what `Network::from_weights` and PyTorch read), attention mode in the
    /// metadata.
    pub fn to_weights(&self) -> Weights {
        let mut w = Weights::default();
        for s in &self.slots {
            let v = self.params[s.offset..s.offset + s.len].iter().map(|x| x.to_f32().unwrap_or(f32::NAN)).collect();
            w.tensors.insert(s.name.clone(), Tensor::f32(s.shape.clone(), v));
        }
        for (prefix, st) in &self.stats {
            let c = st.mean.len();
            w.tensors.insert(names::part(prefix, names::RUNNING[0]), Tensor::f32(vec![c], st.mean.clone()));
            w.tensors.insert(names::part(prefix, names::RUNNING[1]), Tensor::f32(vec![c], st.var.clone()));
            w.tensors.insert(
                names::part(prefix, names::BATCHES_TRACKED),
                Tensor { shape: vec![], data: TensorData::I64(vec![st.batches]) },
            );
        }
        w.metadata.insert("fastreg.attention".into(), self.arch.attention.as_str().into());
        w
    }

    fn slot(&self, name: &str) -> &Slot {
        // names come from `Arch::layout`, which built the index
        &self.slots[self.index[name]]
    }

    pub fn p(&self, name: &str) -> &[T] {
        let s = self.slot(name);
        &self.params[s.offset..s.offset + s.len]
    }

    fn add_grad(&self, grads: &mut [T], name: &str, g: &[T]) {
        let s = self.slot(name);
        for (a, b) in grads[s.offset..s.offset + s.len].iter_mut().zip(g) {
            *a += *b;
        }
    }

    /// Folds a forward pass's batch statistics into the running ones: `r ← (1−m) r + m·s`, with the
    /// unbiased variance (PyTorch BatchNorm).
    pub fn apply_stats(&mut self, stats: &[BatchStats], momentum: f64) {
        for b in stats {
            if let Some(st) = self.stats.get_mut(&b.prefix) {
                let unbias = if b.count > 1.0 { b.count / (b.count - 1.0) } else { 1.0 };
                for k in 0..st.mean.len() {
                    st.mean[k] = ((1.0 - momentum) * f64::from(st.mean[k]) + momentum * b.mean[k]) as f32;
                    st.var[k] = ((1.0 - momentum) * f64::from(st.var[k]) + momentum * b.var[k] * unbias) as f32;
                }
                st.batches += 1;
            }
        }
    }
}

/// The geometry of one cloud that does not depend on the weights: FPS centres, ball-query groups,
/// FP three-NN weights and the self-attention graph.
#[derive(Clone, Debug)]
pub struct CloudGeometry {
    /// The input points (level 0).
    pub input: Vec<[f32; 3]>,
    /// Per SA level, the centres.
    pub centres: Vec<Vec<[f32; 3]>>,
    /// Per SA level, `npoint × nsample` indices into the previous level (level 0: the input).
    pub groups: Vec<Vec<u32>>,
    /// Per keypoint, the three nearest SA4 centres and their normalised inverse-distance weights.
    pub fp_nn: Vec<([usize; 3], [f32; 3])>,
    /// Incoming edges of the spatial kNN graph over the keypoints.
    pub self_edges: Edges,
}

impl CloudGeometry {
    pub fn new(arch: &Arch, xyz: &[[f32; 3]]) -> Result<Self> {
        if xyz.is_empty() {
            return Err(Error::Input("cannot train on an empty cloud".into()));
        }
        if let Some(i) = xyz.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(Error::Input(format!("point {i} has a non-finite coordinate")));
        }
        let (mut centres, mut groups) = (Vec::new(), Vec::new());
        let mut prev: Vec<[f32; 3]> = xyz.to_vec();
        for s in &arch.sa {
            let idx = farthest_point_sampling(&prev, s.npoint);
            let c: Vec<[f32; 3]> = idx.iter().map(|&i| prev[i as usize]).collect();
            groups.push(ball_query_points(&prev, &c, s.radius, s.nsample));
            prev = c.clone();
            centres.push(c);
        }
        let fp_nn = centres[2]
            .iter()
            .map(|q| {
                let (ii, d2) = three_nn(*q, &centres[3]);
                let w: [f32; 3] = d2.map(|d| 1.0 / (d.sqrt() + 1e-8));
                let s = (w[0] + w[1]) + w[2];
                (ii, w.map(|v| v / s))
            })
            .collect();
        let self_edges = spatial_knn_graph_k(&centres[2], arch.k);
        Ok(Self { input: xyz.to_vec(), centres, groups, fp_nn, self_edges })
    }

    pub fn keypoints(&self) -> &[[f32; 3]] {
        &self.centres[2]
    }
}

/// One training pair, ready for the network.
#[derive(Clone, Debug)]
pub struct PreparedPair {
    /// Source and target: geometry and per-point intensity.
    pub clouds: [(CloudGeometry, Vec<f32>); 2],
    /// Ground-truth target keypoint per source keypoint (semantics §3: NN of `T·kp0` among kp1, < 1.6 m).
    pub gt: Vec<Option<u32>>,
}

impl PreparedPair {
    pub fn new(
        arch: &Arch,
        source: (&[[f32; 3]], &[f32]),
        target: (&[[f32; 3]], &[f32]),
        target_from_source: &Pose,
        radius: f64,
    ) -> Result<Self> {
        for (name, (x, i)) in [("source", source), ("target", target)] {
            if x.len() != i.len() {
                return Err(Error::Input(format!("{name}: {} positions but {} intensities", x.len(), i.len())));
            }
        }
        let (gs, gt_) = rayon::join(|| CloudGeometry::new(arch, source.0), || CloudGeometry::new(arch, target.0));
        let (gs, gtg) = (gs?, gt_?);
        let gt = ground_truth(gs.keypoints(), gtg.keypoints(), target_from_source, radius);
        Ok(Self { clouds: [(gs, source.1.to_vec()), (gtg, target.1.to_vec())], gt })
    }

    pub fn positives(&self) -> usize {
        self.gt.iter().filter(|g| g.is_some()).count()
    }
}

/// Spec §3: for each source keypoint, the nearest target keypoint to `T·kp0` (Euclidean) if closer
/// than `radius` (strict).
pub fn ground_truth(kp0: &[[f32; 3]], kp1: &[[f32; 3]], target_from_source: &Pose, radius: f64) -> Vec<Option<u32>> {
    let m = fastreg_registration::transform::to_rows(target_from_source);
    kp0.par_iter()
        .map(|p| {
            let p = p.map(f64::from);
            let q: [f64; 3] = std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3]);
            let (mut best, mut bi) = (f64::INFINITY, 0u32);
            for (j, t) in kp1.iter().enumerate() {
                let d = (0..3).map(|a| (q[a] - f64::from(t[a])).powi(2)).sum::<f64>();
                if d < best {
                    best = d;
                    bi = j as u32;
                }
            }
            (best.sqrt() < radius).then_some(bi)
        })
        .collect()
}

/// Loss settings (semantics §3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossConfig {
    pub temperature: f64,
    pub lambda: f64,
    pub bn_eps: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self { temperature: 0.01, lambda: 10.0, bn_eps: crate::model::BN_EPS }
    }
}

/// The outcome of one forward + backward pass over a batch.
#[derive(Clone, Debug)]
pub struct StepOutput<T> {
    /// The official batch loss: `−ΣP_pos/N_pos + λ ΣP_neg/N_neg` over the whole batch.
    pub loss: f64,
    /// Gradient of `loss` in the layout of [`TrainModel::params`].
    pub grads: Vec<T>,
    /// Rows with a ground-truth match, and those whose argmax is that match.
    pub positives: usize,
    pub correct: usize,
    pub stats: Vec<BatchStats>,
    /// Wall seconds: encoder forward, attention + loss forward, attention backward, encoder backward.
    pub times: [f64; 4],
}

/// An SA layer's forward state.
struct SaCache<T> {
    x0: Vec<T>,
    src: Vec<u32>,
    mult: Vec<T>,
    seg: Vec<usize>,
    fwd: stack::Forward<T>,
    /// `(first row, first point)` of each cloud, and the totals last.
    clouds: Vec<(usize, usize)>,
}

struct FpCache<T> {
    x: Vec<T>,
    bn: [BnCache<T>; 2],
}

struct CgCache<T> {
    x: Vec<T>,
    af: Vec<T>,
    as_: Vec<T>,
    bf: Vec<T>,
    bs: Vec<T>,
    arg: Vec<u32>,
    bn: BnCache<T>,
}

mod step;
