//! The trainable FastReg network: the forward pass in training mode (BatchNorm on batch statistics,
//! semantics §1-2) and its backward pass, over a batch of pairs, built from [`super::ops`].
//!
//! Layout of a batch: cloud `2b` is pair b's source, `2b + 1` its target (semantics §1 "Input"). BatchNorm
//! pools every cloud of the batch (SA/FP: all grouped rows, duplicates counted by multiplicity); the
//! self-attention conv runs once over the sources and once over the targets (two BN batches, running
//! stats updated twice); the cross conv runs over all nodes, cloud-0 nodes aggregating 0 (semantics §2).

use crate::names;
use std::collections::{BTreeMap, HashMap};
use std::mem::MaybeUninit;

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
            st.mean = w.get(&names::part(&prefix, names::RUNNING[0]), &[c])?.to_vec();
            st.var = w.get(&names::part(&prefix, names::RUNNING[1]), &[c])?.to_vec();
            st.batches = w
                .tensors
                .get(&names::part(&prefix, names::BATCHES_TRACKED))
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
            w.tensors.insert(names::part(&prefix, names::RUNNING[0]), Tensor::f32(vec![c], st.mean.clone()));
            w.tensors.insert(names::part(&prefix, names::RUNNING[1]), Tensor::f32(vec![c], st.var.clone()));
            w.tensors.insert(
                names::part(&prefix, names::BATCHES_TRACKED),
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

/// Row-parallel `y = x Wᵀ` (no bias).
fn plinear<T: Real>(x: &[T], rows: usize, w: &[T], inp: usize, out: usize) -> Vec<T> {
    assert_eq!(x.len(), rows * inp, "plinear: input is not {rows}×{inp}");
    // written without a zeroing pass (recycled heap memory would be zeroed, then overwritten)
    let mut y = Vec::with_capacity(rows * out);
    y.spare_capacity_mut()[..rows * out].par_chunks_mut(ROW_CHUNK * out).zip(x.par_chunks(ROW_CHUNK * inp)).for_each(
        |(yc, xc)| {
            T::gemm_uninit(xc.len() / inp, inp, out, xc, w, 1, inp as isize, yc);
        },
    );
    // SAFETY: the chunkings of `x` (rows×inp, asserted) and `y` pair up block for block, and
    // `gemm_uninit` writes every element of its block.
    unsafe { y.set_len(rows * out) };
    y
}

/// A linear layer's input in its backward pass: stored rows, or `relu(γ x̂ + β)` recomputed from the
/// previous BatchNorm's cache block by block (never materialised whole).
#[derive(Clone, Copy)]
enum Input<'a, T> {
    Rows(&'a [T]),
    BnRelu(&'a BnCache<T>, &'a [T], &'a [T]),
}

/// Row-parallel gradients of [`plinear`]: `(dx, dW)` (dx empty unless `need_dx`); dW summed over
/// blocks in order.
fn plinear_backward<T: Real>(
    x: Input<T>,
    dy: &[T],
    w: &[T],
    inp: usize,
    out: usize,
    need_dx: bool,
) -> (Vec<T>, Vec<T>) {
    let rows = dy.len() / out;
    let mut dx = Vec::new();
    let block = |b: usize, dxc: Option<&mut [MaybeUninit<T>]>| -> Vec<T> {
        let (r0, r1) = (b * ROW_CHUNK, ((b + 1) * ROW_CHUNK).min(rows));
        let dc = &dy[r0 * out..r1 * out];
        let xc: std::borrow::Cow<[T]> = match x {
            Input::Rows(v) => std::borrow::Cow::Borrowed(&v[r0 * inp..r1 * inp]),
            Input::BnRelu(bn, g, be) => {
                std::borrow::Cow::Owned(bn_relu_rows(&bn.xhat[r0 * inp..r1 * inp], &g[..inp], &be[..inp]))
            }
        };
        let n = r1 - r0;
        let mut dw = vec![T::zero(); out * inp];
        T::gemm_strided(out, n, inp, dc, 1, out as isize, &xc, inp as isize, 1, &mut dw, false);
        if let Some(dxc) = dxc {
            T::gemm_uninit(n, out, inp, dc, w, inp as isize, 1, dxc);
        }
        dw
    };
    let parts: Vec<Vec<T>> = if need_dx {
        dx.reserve_exact(rows * inp);
        let parts = dx.spare_capacity_mut()[..rows * inp]
            .par_chunks_mut(ROW_CHUNK * inp)
            .enumerate()
            .map(|(b, dxc)| block(b, Some(dxc)))
            .collect();
        // SAFETY: block b writes all of its chunk, rows b·ROW_CHUNK.. of `dx` (`gemm_uninit` writes
        // every element of the n×inp block it is given).
        unsafe { dx.set_len(rows * inp) };
        parts
    } else {
        (0..rows.div_ceil(ROW_CHUNK)).into_par_iter().map(|b| block(b, None)).collect()
    };
    let mut dw = vec![T::zero(); out * inp];
    for p in parts {
        for (s, v) in dw.iter_mut().zip(p) {
            *s += v;
        }
    }
    (dx, dw)
}

fastreg_simd::dispatch! {
    /// `relu(γ x̂ + β)` row by row (the recomputed input of a linear layer's backward).
    fn bn_relu_rows / bn_relu_rows_at <S, T: Real>(_s, xhat: &[T], g: &[T], be: &[T]) -> Vec<T> {
        let c = g.len();
        let mut out = vec![T::zero(); xhat.len()];
        for (o, h) in out.chunks_exact_mut(c).zip(xhat.chunks_exact(c)) {
            for (((o, h), g), b) in o.iter_mut().zip(h).zip(g).zip(&be[..c]) {
                *o = (*g * *h + *b).max(T::zero());
            }
        }
        out
    }
}

fn record<T: Real>(stats: &mut Vec<BatchStats>, prefix: String, s: &BnStats<T>) {
    let f = |v: &[T]| v.iter().map(|x| x.to_f64().unwrap_or(f64::NAN)).collect();
    stats.push(BatchStats { prefix, mean: f(&s.mean), var: f(&s.var), count: s.count.to_f64().unwrap_or(0.0) });
}

/// `[W_top | W_bot]` (`d × 2d`) split into two contiguous `d × d` halves.
fn halves<T: Real>(w: &[T], d: usize) -> (Vec<T>, Vec<T>) {
    let top = (0..d).flat_map(|o| w[o * 2 * d..o * 2 * d + d].iter().copied()).collect();
    let bot = (0..d).flat_map(|o| w[o * 2 * d + d..(o + 1) * 2 * d].iter().copied()).collect();
    (top, bot)
}

fn join_halves<T: Real>(top: &[T], bot: &[T], d: usize) -> Vec<T> {
    (0..d).flat_map(|o| top[o * d..(o + 1) * d].iter().chain(&bot[o * d..(o + 1) * d]).copied()).collect()
}

fn to_t<T: Real>(v: &[f32]) -> Vec<T> {
    v.iter().map(|x| T::cast(f64::from(*x))).collect()
}

impl<T: Real> TrainModel<T> {
    /// SA layer `l` over every cloud: gather `[x_nbr − centre, f_nbr]` for each group's distinct rows
    /// (multiplicity = copies), (conv + BN + ReLU)*, max over the group. Beyond SA1 the first layer's
    /// feature part `W_f f` is computed once per point and gathered (`stack::Gathered`).
    fn sa_forward(
        &self,
        l: usize,
        geo: &[&CloudGeometry],
        prev_xyz: &[&[[f32; 3]]],
        feat: &[T],
        cin: usize,
        stats: &mut Vec<BatchStats>,
    ) -> (Vec<T>, SaCache<T>) {
        let spec = &self.arch.sa[l];
        let ns = spec.nsample;
        // SA1's single input channel rides in the rows; deeper levels gather `W_f f`
        let gather = cin > 1;
        let (mut x0, mut src, mut mult, mut seg) = (Vec::new(), Vec::new(), Vec::new(), vec![0usize]);
        let mut clouds = vec![(0usize, 0usize)];
        let mut offset = 0;
        for (c, g) in geo.iter().enumerate() {
            let pts = prev_xyz[c];
            for (k, ctr) in g.centres[l].iter().enumerate() {
                let grp = &g.groups[l][k * ns..(k + 1) * ns];
                let uniq = 1 + grp[1..].iter().take_while(|&&x| x != grp[0]).count();
                for (u, &n) in grp[..uniq].iter().enumerate() {
                    let p = pts[n as usize];
                    x0.extend((0..3).map(|a| T::cast(f64::from(p[a] - ctr[a]))));
                    let row = offset + n as usize;
                    if !gather {
                        x0.extend_from_slice(&feat[row * cin..(row + 1) * cin]);
                    }
                    src.push(row as u32);
                    mult.push(T::cast(if u == 0 { (ns - uniq + 1) as f64 } else { 1.0 }));
                }
                seg.push(src.len());
            }
            offset += pts.len();
            clouds.push((src.len(), offset));
        }
        let eps = T::cast(LossConfig::default().bn_eps);
        let (wx, wf) = self.first_layer_split(l, cin);
        let c1 = spec.channels[1];
        let pf = if gather { plinear(feat, offset, &wf, cin, c1) } else { Vec::new() };
        let layers = self.sa_stack(l, gather.then_some(&wx[..]));
        let gathered = gather.then_some(stack::Gathered { src: &src, pf: &pf });
        let mut fwd = stack::forward(&x0, gathered, &mult, &layers, &seg, eps);
        for (k, st) in fwd.layers.iter().enumerate() {
            let prefix = Arch::sa_prefix(l, k);
            record(stats, names::conv_bn(&prefix), &st.stats);
        }
        let out = std::mem::take(&mut fwd.out);
        (out, SaCache { x0, src, mult, seg, fwd, clouds })
    }

    /// SA level `l`'s layers as a fused stack; with `wx`, the first layer is its relative-xyz part.
    fn sa_stack<'a>(&'a self, l: usize, wx: Option<&'a [T]>) -> Vec<stack::Layer<'a, T>> {
        let ch = &self.arch.sa[l].channels;
        (0..ch.len() - 1)
            .map(|k| {
                let prefix = Arch::sa_prefix(l, k);
                let (w, inp) = match (k, wx) {
                    (0, Some(wx)) => (wx, 3),
                    _ => (self.p(&names::conv_weight(&prefix)), ch[k]),
                };
                stack::Layer {
                    w,
                    gamma: self.p(&names::weight(&names::conv_bn(&prefix))),
                    beta: self.p(&names::bias(&names::conv_bn(&prefix))),
                    inp,
                    out: ch[k + 1],
                }
            })
            .collect()
    }

    /// The first layer's `W = [W_x | W_f]` (`c1 × (3 + cin)`) as `W_x` (`c1 × 3`) and `W_f` (`c1 × cin`).
    fn first_layer_split(&self, l: usize, cin: usize) -> (Vec<T>, Vec<T>) {
        let w = self.p(&names::conv_weight(&Arch::sa_prefix(l, 0)));
        let width = 3 + cin;
        let wx = w.chunks_exact(width).flat_map(|r| r[..3].iter().copied()).collect();
        let wf = w.chunks_exact(width).flat_map(|r| r[3..].iter().copied()).collect();
        (wx, wf)
    }

    /// Backward of [`sa_forward`](Self::sa_forward) (`feat`: the same input features); returns
    /// d(previous level's features) when `need_input` (the input intensities need none).
    #[allow(clippy::too_many_arguments)]
    fn sa_backward(
        &self,
        l: usize,
        cache: &SaCache<T>,
        feat: &[T],
        dout: &[T],
        cin: usize,
        n_prev: usize,
        need_input: bool,
        grads: &mut [T],
    ) -> Option<Vec<T>> {
        let gather = cin > 1;
        let (wx, wf) = self.first_layer_split(l, cin);
        let layers = self.sa_stack(l, gather.then_some(&wx[..]));
        let (grads_l, d0) =
            stack::backward(&cache.x0, &cache.mult, &layers, &cache.seg, &cache.fwd, dout, need_input || gather);
        for (k, g) in grads_l.iter().enumerate() {
            let prefix = Arch::sa_prefix(l, k);
            self.add_grad(grads, &names::weight(&names::conv_bn(&prefix)), &g.dgamma);
            self.add_grad(grads, &names::bias(&names::conv_bn(&prefix)), &g.dbeta);
            if k > 0 || !gather {
                self.add_grad(grads, &names::conv_weight(&prefix), &g.dw);
            }
        }
        let d0 = d0?;
        let prefix0 = names::conv_weight(&Arch::sa_prefix(l, 0));
        if !gather {
            // d x0: scatter the feature columns to the source rows (a unique row's gradient already sums
            // its copies)
            let width = 3 + cin;
            let mut df = vec![T::zero(); n_prev * cin];
            for (r, &s) in cache.src.iter().enumerate() {
                let s = s as usize;
                for c in 0..cin {
                    df[s * cin + c] += d0[r * width + 3 + c];
                }
            }
            return need_input.then_some(df);
        }
        // d0 is the first layer's d h: d(W_f f) per point is the sum over the rows gathered from it
        // (each cloud's rows read only its own points, so the clouds scatter in parallel)
        let c1 = self.arch.sa[l].channels[1];
        let mut dpf = vec![T::zero(); n_prev * c1];
        let mut parts = Vec::with_capacity(cache.clouds.len());
        let mut rest = &mut dpf[..];
        for w in cache.clouds.windows(2) {
            let (mine, tail) = rest.split_at_mut((w[1].1 - w[0].1) * c1);
            parts.push((w[0], w[1].0, mine));
            rest = tail;
        }
        parts.into_par_iter().for_each(|((r0, p0), r1, d)| {
            for r in r0..r1 {
                let s = cache.src[r] as usize - p0;
                for (a, b) in d[s * c1..(s + 1) * c1].iter_mut().zip(&d0[r * c1..(r + 1) * c1]) {
                    *a += *b;
                }
            }
        });
        let (df, dwf) = plinear_backward(Input::Rows(feat), &dpf, &wf, cin, c1, need_input);
        let dwx = &grads_l[0].dw;
        let dw0: Vec<T> =
            (0..c1).flat_map(|o| dwx[o * 3..o * 3 + 3].iter().chain(&dwf[o * cin..(o + 1) * cin]).copied()).collect();
        self.add_grad(grads, &prefix0, &dw0);
        need_input.then_some(df)
    }

    /// FP over every cloud: three-NN interpolation of SA4 onto the keypoints, `[interp, f3]` →
    /// 2 × (conv + BN + ReLU), plus `f3`.
    fn fp_forward(
        &self,
        geo: &[&CloudGeometry],
        f3: &[T],
        f4: &[T],
        stats: &mut Vec<BatchStats>,
    ) -> (Vec<T>, FpCache<T>) {
        let [cin, hid, d] = self.arch.fp;
        let c4 = cin - d;
        let (n3, n4) = (self.arch.sa[2].npoint, self.arch.sa[3].npoint);
        let rows = geo.len() * n3;
        let mut x = vec![T::zero(); rows * cin];
        for (c, g) in geo.iter().enumerate() {
            for (i, (ii, w)) in g.fp_nn.iter().enumerate() {
                let r = c * n3 + i;
                let row = &mut x[r * cin..(r + 1) * cin];
                for k in 0..3 {
                    let wk = T::cast(f64::from(w[k]));
                    let src = &f4[(c * n4 + ii[k]) * c4..(c * n4 + ii[k] + 1) * c4];
                    for ch in 0..c4 {
                        row[ch] += wk * src[ch];
                    }
                }
                row[c4..].copy_from_slice(&f3[r * d..(r + 1) * d]);
            }
        }
        let eps = T::cast(LossConfig::default().bn_eps);
        let (p0, p1) = (Arch::fp_prefix(0), Arch::fp_prefix(1));
        let h0 = plinear(&x, rows, self.p(&names::conv_weight(&p0)), cin, hid);
        let (g0, b0) = (self.p(&names::weight(&names::conv_bn(&p0))), self.p(&names::bias(&names::conv_bn(&p0))));
        let (a1, bn0) = batchnorm_train_act(&h0, hid, None, g0, b0, eps, true);
        let h1 = plinear(&a1, rows, self.p(&names::conv_weight(&p1)), hid, d);
        let (mut out, bn1) = batchnorm_train(
            &h1,
            d,
            None,
            self.p(&names::weight(&names::conv_bn(&p1))),
            self.p(&names::bias(&names::conv_bn(&p1))),
            eps,
        );
        for (o, f) in out.iter_mut().zip(f3) {
            *o = o.max(T::zero()) + *f;
        }
        record(stats, names::conv_bn(&p0), &bn0.stats);
        record(stats, names::conv_bn(&p1), &bn1.stats);
        (out, FpCache { x, bn: [bn0, bn1] })
    }

    /// Backward of [`fp_forward`](Self::fp_forward): `(d f3, d f4)`.
    fn fp_backward(&self, geo: &[&CloudGeometry], cache: &FpCache<T>, dout: &[T], grads: &mut [T]) -> (Vec<T>, Vec<T>) {
        let [cin, hid, d] = self.arch.fp;
        let c4 = cin - d;
        let (n3, n4) = (self.arch.sa[2].npoint, self.arch.sa[3].npoint);
        let (p0, p1) = (Arch::fp_prefix(0), Arch::fp_prefix(1));
        let (g0, b0) = (self.p(&names::weight(&names::conv_bn(&p0))), self.p(&names::bias(&names::conv_bn(&p0))));
        let (g1, b1) = (self.p(&names::weight(&names::conv_bn(&p1))), self.p(&names::bias(&names::conv_bn(&p1))));
        let mut df3 = dout.to_vec();
        let (dh1, dg1, db1) = batchnorm_train_act_backward(dout, d, None, g1, Some(b1), &cache.bn[1]);
        self.add_grad(grads, &names::weight(&names::conv_bn(&p1)), &dg1);
        self.add_grad(grads, &names::bias(&names::conv_bn(&p1)), &db1);
        let w1 = self.p(&names::conv_weight(&p1));
        let (da1, dw1) = plinear_backward(Input::BnRelu(&cache.bn[0], g0, b0), &dh1, w1, hid, d, true);
        self.add_grad(grads, &names::conv_weight(&p1), &dw1);
        let (dh0, dg0, db0) = batchnorm_train_act_backward(&da1, hid, None, g0, Some(b0), &cache.bn[0]);
        self.add_grad(grads, &names::weight(&names::conv_bn(&p0)), &dg0);
        self.add_grad(grads, &names::bias(&names::conv_bn(&p0)), &db0);
        let (dx, dw0) = plinear_backward(Input::Rows(&cache.x), &dh0, self.p(&names::conv_weight(&p0)), cin, hid, true);
        self.add_grad(grads, &names::conv_weight(&p0), &dw0);
        let mut df4 = vec![T::zero(); geo.len() * n4 * c4];
        for (c, g) in geo.iter().enumerate() {
            for (i, (ii, w)) in g.fp_nn.iter().enumerate() {
                let r = c * n3 + i;
                for k in 0..3 {
                    let wk = T::cast(f64::from(w[k]));
                    let dst = (c * n4 + ii[k]) * c4;
                    for ch in 0..c4 {
                        df4[dst + ch] += wk * dx[r * cin + ch];
                    }
                }
                for ch in 0..d {
                    df3[r * d + ch] += dx[r * cin + c4 + ch];
                }
            }
        }
        (df3, df4)
    }

    /// CGConv (semantics §2) with sources = targets = the rows of `x`: `out_i = BN(max_{j→i} σ(lin_f
    /// [x_i‖x_j]) softplus(lin_s [x_i‖x_j])) + x_i`, 0 aggregated by nodes without edges.
    fn cg_forward(&self, conv: usize, x: &[T], edges: &Edges, stats: &mut Vec<BatchStats>) -> (Vec<T>, CgCache<T>) {
        let d = self.arch.dim();
        let n = x.len() / d;
        let pre = names::cgconv(conv);
        let (ft, fb) = halves(self.p(&names::weight(&names::part(&pre, names::CGCONV_LINEARS[0]))), d);
        let (st, sb) = halves(self.p(&names::weight(&names::part(&pre, names::CGCONV_LINEARS[1]))), d);
        let af = linear(x, n, &ft, Some(self.p(&names::bias(&names::part(&pre, names::CGCONV_LINEARS[0])))), d, d);
        let as_ = linear(x, n, &st, Some(self.p(&names::bias(&names::part(&pre, names::CGCONV_LINEARS[1])))), d, d);
        let bf = linear(x, n, &fb, None, d, d);
        let bs = linear(x, n, &sb, None, d, d);
        let (aggr, arg) = gate_max(&af, &as_, &bf, &bs, edges, d);
        let eps = T::cast(LossConfig::default().bn_eps);
        let (mut y, bn) = batchnorm_train(
            &aggr,
            d,
            None,
            self.p(&names::weight(&names::cgconv_bn(&pre))),
            self.p(&names::bias(&names::cgconv_bn(&pre))),
            eps,
        );
        for (o, v) in y.iter_mut().zip(x) {
            *o += *v;
        }
        record(stats, names::cgconv_bn(&pre), &bn.stats);
        (y, CgCache { x: x.to_vec(), af, as_, bf, bs, arg, bn })
    }

    fn cg_backward(&self, conv: usize, cache: &CgCache<T>, dout: &[T], grads: &mut [T]) -> Vec<T> {
        let d = self.arch.dim();
        let n = cache.x.len() / d;
        let pre = names::cgconv(conv);
        let (daggr, dg, db) =
            batchnorm_train_backward(dout, d, None, self.p(&names::weight(&names::cgconv_bn(&pre))), &cache.bn);
        self.add_grad(grads, &names::weight(&names::cgconv_bn(&pre)), &dg);
        self.add_grad(grads, &names::bias(&names::cgconv_bn(&pre)), &db);
        let [daf, das, dbf, dbs] =
            gate_max_backward(&cache.af, &cache.as_, &cache.bf, &cache.bs, &cache.arg, &daggr, d, n);
        let mut dx = dout.to_vec();
        for (lin, da, dbb) in [("lin_f", &daf, &dbf), ("lin_s", &das, &dbs)] {
            let (top, bot) = halves(self.p(&names::weight(&names::part(&pre, lin))), d);
            let (dx1, dwt, dbias) = linear_backward(&cache.x, da, n, &top, d, d);
            let (dx2, dwb, _) = linear_backward(&cache.x, dbb, n, &bot, d, d);
            self.add_grad(grads, &names::weight(&names::part(&pre, lin)), &join_halves(&dwt, &dwb, d));
            self.add_grad(grads, &names::bias(&names::part(&pre, lin)), &dbias);
            for ((o, a), b) in dx.iter_mut().zip(dx1).zip(dx2) {
                *o += a + b;
            }
        }
        dx
    }

    /// Forward and backward over a batch; `None` when no pair has a ground-truth correspondence (the
    /// official code would divide by zero, semantics §3).
    pub fn step(&self, batch: &[PreparedPair], loss_cfg: &LossConfig) -> Option<StepOutput<T>> {
        self.run(batch, loss_cfg, true)
    }

    /// The forward pass of [`Self::step`] alone, in training mode: loss, accuracy and the BN batch
    /// statistics, `grads` left empty (BN re-estimation needs no gradient).
    pub fn forward_stats(&self, batch: &[PreparedPair], loss_cfg: &LossConfig) -> Option<StepOutput<T>> {
        self.run(batch, loss_cfg, false)
    }

    fn run(&self, batch: &[PreparedPair], loss_cfg: &LossConfig, backward: bool) -> Option<StepOutput<T>> {
        let npos_total: usize = batch.iter().map(PreparedPair::positives).sum();
        if npos_total == 0 || batch.is_empty() {
            return None;
        }
        let geo: Vec<&CloudGeometry> = batch.iter().flat_map(|p| p.clouds.iter().map(|c| &c.0)).collect();
        let nc = geo.len();
        let (n3, d) = (self.arch.keypoints(), self.arch.dim());
        let mut stats = Vec::new();
        let mut clock = std::time::Instant::now();
        let mut times = [0f64; 4];
        let mut lap = |slot: usize| {
            times[slot] = clock.elapsed().as_secs_f64();
            clock = std::time::Instant::now();
        };

        // encoder
        let inten: Vec<T> = batch.iter().flat_map(|p| p.clouds.iter().flat_map(|c| to_t::<T>(&c.1))).collect();
        let mut levels: Vec<Vec<T>> = Vec::new();
        let mut caches = Vec::new();
        let mut cin = 1;
        let inputs: Vec<&[[f32; 3]]> =
            batch.iter().flat_map(|p| p.clouds.iter().map(|c| c.0.input.as_slice())).collect();
        for l in 0..4 {
            let prev_xyz: Vec<&[[f32; 3]]> =
                if l == 0 { inputs.clone() } else { geo.iter().map(|g| g.centres[l - 1].as_slice()).collect() };
            let feat = if l == 0 { &inten } else { &levels[l - 1] };
            let (out, cache) = self.sa_forward(l, &geo, &prev_xyz, feat, cin, &mut stats);
            cin = *self.arch.sa[l].channels.last().unwrap_or(&cin);
            levels.push(out);
            caches.push(cache);
        }
        let (fenc, fp_cache) = self.fp_forward(&geo, &levels[2], &levels[3], &mut stats);
        lap(0);

        // attention
        let attention = self.arch.attention;
        let mut f = fenc.clone();
        let mut self_caches = Vec::new();
        let mut cross_cache = None;
        if attention != AttentionMode::None {
            for side in 0..2 {
                let rows: Vec<usize> = (0..nc).filter(|c| c % 2 == side).collect();
                let x: Vec<T> = rows.iter().flat_map(|&c| f[c * n3 * d..(c + 1) * n3 * d].iter().copied()).collect();
                let mut edges: Edges = Vec::with_capacity(rows.len() * n3);
                for (k, &c) in rows.iter().enumerate() {
                    edges.extend(geo[c].self_edges.iter().map(|e| e.iter().map(|j| j + (k * n3) as u32).collect()));
                }
                let (y, cache) = self.cg_forward(1, &x, &edges, &mut stats);
                for (k, &c) in rows.iter().enumerate() {
                    f[c * n3 * d..(c + 1) * n3 * d].copy_from_slice(&y[k * n3 * d..(k + 1) * n3 * d]);
                }
                self_caches.push((rows, cache));
            }
            let ff32: Vec<f32> = f.iter().map(|v| v.to_f32().unwrap_or(f32::NAN)).collect();
            let mut edges: Edges = vec![Vec::new(); nc * n3];
            for b in 0..batch.len() {
                let (s, t) = (2 * b, 2 * b + 1);
                let fs = &ff32[s * n3 * d..(s + 1) * n3 * d];
                let ft = &ff32[t * n3 * d..(t + 1) * n3 * d];
                let mut link = |from: usize, to: usize, table: Vec<Vec<u32>>| {
                    for (j, row) in table.iter().enumerate() {
                        for &i in row {
                            edges[to * n3 + i as usize].push((from * n3 + j) as u32);
                        }
                    }
                };
                link(s, t, cosine_knn_k(fs, ft, d, self.arch.k));
                if attention == AttentionMode::Symmetric {
                    link(t, s, cosine_knn_k(ft, fs, d, self.arch.k));
                }
            }
            let (y, cache) = self.cg_forward(2, &f, &edges, &mut stats);
            f = y;
            cross_cache = Some(cache);
        }

        // loss (semantics §3), batch-normalised: pair b's loss weighs npos_b / N_pos
        let norm = l2_normalise(&f, d);
        let mut dnorm = if backward { vec![T::zero(); f.len()] } else { Vec::new() };
        let (mut loss, mut correct) = (0f64, 0usize);
        let (temp, lambda) = (T::cast(loss_cfg.temperature), T::cast(loss_cfg.lambda));
        for (b, pair) in batch.iter().enumerate() {
            let (s, t) = (2 * b, 2 * b + 1);
            let fs = &norm[s * n3 * d..(s + 1) * n3 * d];
            let ft = &norm[t * n3 * d..(t + 1) * n3 * d];
            let Some((lb, grad, npos)) = match_loss(fs, ft, d, &pair.gt, temp, lambda, backward) else {
                continue;
            };
            let w = npos as f64 / npos_total as f64;
            loss += w * lb.to_f64().unwrap_or(f64::NAN);
            if let Some((d0, d1)) = grad {
                let wt = T::cast(w);
                for (o, v) in dnorm[s * n3 * d..(s + 1) * n3 * d].iter_mut().zip(d0) {
                    *o = v * wt;
                }
                for (o, v) in dnorm[t * n3 * d..(t + 1) * n3 * d].iter_mut().zip(d1) {
                    *o = v * wt;
                }
            }
            correct += count_correct(fs, ft, d, &pair.gt);
        }

        lap(1);
        if !backward {
            return Some(StepOutput { loss, grads: Vec::new(), positives: npos_total, correct, stats, times });
        }

        // backward
        let mut grads = vec![T::zero(); self.params.len()];
        let mut df = l2_normalise_backward(&f, &dnorm, d);
        if let Some(cache) = &cross_cache {
            df = self.cg_backward(2, cache, &df, &mut grads);
        }
        for (rows, cache) in self_caches.iter().rev() {
            let dy: Vec<T> = rows.iter().flat_map(|&c| df[c * n3 * d..(c + 1) * n3 * d].iter().copied()).collect();
            let dx = self.cg_backward(1, cache, &dy, &mut grads);
            for (k, &c) in rows.iter().enumerate() {
                df[c * n3 * d..(c + 1) * n3 * d].copy_from_slice(&dx[k * n3 * d..(k + 1) * n3 * d]);
            }
        }
        lap(2);
        let (df3, df4) = self.fp_backward(&geo, &fp_cache, &df, &mut grads);
        let mut dlevel = [None, None, Some(df3), Some(df4)];
        for l in (0..4).rev() {
            let Some(dout) = dlevel[l].take() else { continue };
            let cin_l = if l == 0 { 1 } else { *self.arch.sa[l - 1].channels.last().unwrap_or(&1) };
            let n_prev: usize =
                if l == 0 { inputs.iter().map(|x| x.len()).sum() } else { nc * self.arch.sa[l - 1].npoint };
            let feat = if l == 0 { &inten } else { &levels[l - 1] };
            let dprev = self.sa_backward(l, &caches[l], feat, &dout, cin_l, n_prev, l > 0, &mut grads);
            if l > 0 {
                let dprev = dprev.unwrap_or_default();
                dlevel[l - 1] = Some(match dlevel[l - 1].take() {
                    Some(mut acc) => {
                        for (a, v) in acc.iter_mut().zip(dprev) {
                            *a += v;
                        }
                        acc
                    }
                    None => dprev,
                });
            }
        }
        lap(3);
        Some(StepOutput { loss, grads, positives: npos_total, correct, stats, times })
    }
}

/// Rows whose argmax similarity is the ground-truth match.
fn count_correct<T: Real>(f0: &[T], f1: &[T], d: usize, gt: &[Option<u32>]) -> usize {
    let n1 = f1.len() / d;
    gt.iter()
        .enumerate()
        .filter(|(i, g)| {
            let Some(j) = g else { return false };
            let row = &f0[i * d..(i + 1) * d];
            let mut best = (T::neg_infinity(), 0usize);
            for k in 0..n1 {
                let s: T = row.iter().zip(&f1[k * d..(k + 1) * d]).map(|(a, b)| *a * *b).sum();
                if s > best.0 {
                    best = (s, k);
                }
            }
            best.1 == *j as usize
        })
        .count()
}
