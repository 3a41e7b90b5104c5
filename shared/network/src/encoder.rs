//! PointNet++ encoder (semantics §1): four set-abstraction layers and one feature-propagation layer.
//!
//! SA: FPS centres → ball query (first `nsample` in array order) → `[x_nbr − centre, f_nbr]` →
//! (conv + BN + ReLU)* → max over neighbours. Two exact rewrites make it fast:
//! - the first layer's feature part `W_f · f_nbr` is computed once per input point and gathered
//!   (the relative-xyz part, 3 columns, is applied per pair to keep f32 cancellation out of it);
//! - the ball query pads a group by repeating its first hit, and a max ignores duplicates, so only a
//!   group's distinct rows are computed.
//!
//! FP: three-NN inverse-distance interpolation of SA4 onto the SA3 keypoints, `[interp, f3]` →
//! 2 × (conv + BN + ReLU), plus the residual `f3`.

use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use fastreg_registration::fps::farthest_point_sampling_streaming;
use fastreg_registration::search::{BallQuery, dist2};
use rayon::prelude::*;

use crate::aligned::AlignedF32;
use crate::dense::dense_relu;
use crate::model::{Linear, Network, SetAbstraction};
use crate::{Error, Result};

/// Centres per parallel task in an SA layer.
const CHUNK: usize = 32;

thread_local! {
    /// A worker's two ping-pong activation buffers and group offsets for `sa_chunk`.
    static SCRATCH: std::cell::RefCell<(AlignedF32, AlignedF32, Vec<usize>)> = std::cell::RefCell::default();
}

/// Every intermediate of one cloud's encoding (the golden tensors of `../shared/golden`).
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderOutput {
    /// FPS indices per SA level, each into the previous level's points (level 0: into the input).
    pub sa_idx: Vec<Vec<u32>>,
    /// SA outputs, `npoint × channels` row-major.
    pub sa_feat: Vec<Vec<f32>>,
    /// The SA3 centres: the keypoints (512 in the official network).
    pub keypoints: Vec<[f32; 3]>,
    /// The SA4 centres.
    pub sa4_xyz: Vec<[f32; 3]>,
    /// Encoder output `f3 + fp1(...)`, `keypoints × 128`.
    pub features: Vec<f32>,
    /// Multiply-adds the encoding performed (duplicate ball-query rows skipped), for GFLOP/s figures.
    pub macs: u64,
    /// Wall time per step (ms), for the benchmark's per-stage split.
    pub times: EncoderTimes,
}

/// Wall time (ms) of each step of one encoding; SA levels are indexed 0..4.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EncoderTimes {
    /// Farthest point sampling per SA level (wall).
    pub fps: [f64; 4],
    /// Ball query per SA level, thread time summed over workers (it overlaps sampling).
    pub group: [f64; 4],
    /// The shared MLP and max pool per SA level, thread time summed over workers.
    pub mlp: [f64; 4],
    /// Each SA level from start to end (wall).
    pub level: [f64; 4],
    /// Three-NN interpolation and the FP MLP (wall).
    pub fp: f64,
}

impl EncoderTimes {
    /// Wall time of the whole encoding.
    pub fn total(&self) -> f64 {
        self.level.iter().sum::<f64>() + self.fp
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// What one SA layer produces.
struct SaOutput {
    idx: Vec<u32>,
    centres: Vec<[f32; 3]>,
    feat: Vec<f32>,
    macs: u64,
    /// FPS wall time, ball query and MLP thread time summed over workers, layer wall time (ms).
    times: [f64; 4],
}

/// One SA layer on `xyz` (n points) with `feat` (`n × cin`).
///
/// FPS is sequential, so the layer is a pipeline: one thread samples and publishes each centre as
/// it is chosen, while the other builds the ball-query grid and the first layer's per-point
/// products, then groups and runs the MLP on chunks of centres as soon as they exist; when sampling
/// ends, both threads take the remaining chunks. Every chunk is computed the same way whoever takes
/// it, so the output does not depend on the schedule.
fn set_abstraction(layer: &SetAbstraction, xyz: &[[f32; 3]], feat: &[f32], cin: usize) -> SaOutput {
    let wall = Instant::now();
    let (m, ns, radius) = (layer.npoint, layer.nsample, layer.radius);
    let l0 = &layer.mlp[0];
    let c1 = l0.out;
    debug_assert_eq!(l0.inp, 3 + cin);
    let cout = layer.mlp.last().map(|l| l.out).unwrap_or(c1);
    let cmax = layer.mlp.iter().map(|l| l.out).max().unwrap_or(c1);
    let nchunks = m.div_ceil(CHUNK);

    let picks: Vec<AtomicU32> = (0..m).map(|_| AtomicU32::new(0)).collect();
    let picked = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    // the output, handed out chunk by chunk: each chunk index is claimed once (`next`)
    let mut out = vec![0f32; m * cout];
    let slots: Vec<Mutex<Option<&mut [f32]>>> = out.chunks_mut(CHUNK * cout).map(|c| Mutex::new(Some(c))).collect();
    let rows_done = AtomicUsize::new(0);
    let setup: OnceLock<Setup> = OnceLock::new();
    let (group_ns, mlp_ns) = (AtomicU64::new(0), AtomicU64::new(0));

    let work = || {
        let st = setup.get_or_init(|| Setup::new(layer, xyz, feat, cin));
        let ctx = SaCtx { layer, xyz, feat, pf: &st.pf, wx: &st.wx, wf1: &st.wf1, ns, c1, cout };
        let (mut groups, mut hits, mut centres) = (vec![0u32; CHUNK * ns], Vec::new(), Vec::with_capacity(CHUNK));
        loop {
            let c = next.fetch_add(1, Ordering::Relaxed);
            if c >= nchunks {
                break;
            }
            let (first, end) = (c * CHUNK, ((c + 1) * CHUNK).min(m));
            wait_for(&picked, end);
            let t = Instant::now();
            centres.clear();
            centres.extend(picks[first..end].iter().map(|p| xyz[p.load(Ordering::Relaxed) as usize]));
            for (row, ctr) in groups.chunks_mut(ns).zip(&centres) {
                st.query.row(*ctr, radius, row, &mut hits);
            }
            let t_mlp = Instant::now();
            group_ns.fetch_add((t_mlp - t).as_nanos() as u64, Ordering::Relaxed);
            let Some(o) = slots[c].lock().ok().and_then(|mut s| s.take()) else {
                continue;
            };
            // per-thread buffers that outlive the call: no allocation or zeroing per chunk
            let rows = SCRATCH.with_borrow_mut(|(a, b, seg)| {
                if a.len() < CHUNK * ns * cmax {
                    a.resize(CHUNK * ns * cmax);
                    b.resize(CHUNK * ns * cmax);
                }
                sa_chunk(&ctx, &centres, &groups[..(end - first) * ns], o, a, b, seg)
            });
            mlp_ns.fetch_add(t_mlp.elapsed().as_nanos() as u64, Ordering::Relaxed);
            rows_done.fetch_add(rows, Ordering::Relaxed);
        }
    };
    let ((idx, t_fps), ()) = rayon::join(
        || {
            let t = Instant::now();
            let guard = Published(&picked);
            let mut k = 0;
            let idx = farthest_point_sampling_streaming(xyz, m, &mut |i| {
                if let Some(p) = picks.get(k) {
                    p.store(i, Ordering::Relaxed);
                }
                k += 1;
                picked.store(k, Ordering::Release);
            });
            drop(guard);
            let t_fps = ms_since(t);
            work();
            (idx, t_fps)
        },
        work,
    );
    drop(slots);
    let centres: Vec<[f32; 3]> = idx.iter().map(|&i| xyz[i as usize]).collect();
    let rows = rows_done.into_inner();
    // multiply-adds performed: the per-point feature product, then per distinct group row the
    // relative-xyz columns and the remaining layers
    let per_row = 3 * c1 + layer.mlp[1..].iter().map(|l| l.inp * l.out).sum::<usize>();
    let macs = (xyz.len() * cin * c1 + rows * per_row) as u64;
    let cpu = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64 * 1e-6;
    SaOutput { idx, centres, feat: out, macs, times: [t_fps, cpu(&group_ns), cpu(&mlp_ns), ms_since(wall)] }
}

/// Marks every centre as published when dropped, so that a panic in sampling cannot leave the other
/// thread waiting (the panic then propagates from `join`).
struct Published<'a>(&'a AtomicUsize);

impl Drop for Published<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.store(usize::MAX, Ordering::Release);
        }
    }
}

/// Spins, then runs other pool work (the other cloud's layers, when two clouds are encoded side by
/// side) or yields, until `counter` reaches `n`.
fn wait_for(counter: &AtomicUsize, n: usize) {
    let mut spins = 0u32;
    while counter.load(Ordering::Acquire) < n {
        if spins < 2000 {
            std::hint::spin_loop();
            spins += 1;
        } else if rayon::yield_now() != Some(rayon::Yield::Executed) {
            std::thread::yield_now();
        }
    }
}

/// What an SA layer's chunks share and need only the input cloud for.
struct Setup {
    query: BallQuery,
    /// Per input point, the first layer's feature part `W_f · f` (`n × c1`); empty for a 1-channel
    /// input (SA1's intensity), whose product `w_f · f` is formed per row instead: one scalar read
    /// in place of a gathered row.
    pf: Vec<f32>,
    /// The first layer's relative-xyz columns, one vector per axis, and its feature column when the
    /// input has one channel.
    wx: [Vec<f32>; 3],
    wf1: Vec<f32>,
}

impl Setup {
    fn new(layer: &SetAbstraction, xyz: &[[f32; 3]], feat: &[f32], cin: usize) -> Self {
        let l0 = &layer.mlp[0];
        let c1 = l0.out;
        // Split W0 = [W_xyz (c1×3) | W_f (c1×cin)] and precompute P = feat · W_fᵀ per point.
        let wx: [Vec<f32>; 3] = std::array::from_fn(|a| (0..c1).map(|o| l0.w[o * l0.inp + a]).collect());
        let wf: Vec<f32> = (0..c1).flat_map(|o| l0.w[o * l0.inp + 3..(o + 1) * l0.inp].iter().copied()).collect();
        let query = BallQuery::new(xyz, layer.radius);
        if cin == 1 {
            return Self { query, pf: Vec::new(), wx, wf1: wf };
        }
        let mut pf = vec![0f32; xyz.len() * c1];
        crate::dense::dense(&Linear::new(cin, c1, wf, vec![0.0; c1]), feat, xyz.len(), &mut pf, false);
        Self { query, pf, wx, wf1: Vec::new() }
    }
}

/// What every chunk of an SA layer reads.
struct SaCtx<'a> {
    layer: &'a SetAbstraction,
    xyz: &'a [[f32; 3]],
    feat: &'a [f32],
    pf: &'a [f32],
    wx: &'a [Vec<f32>; 3],
    wf1: &'a [f32],
    ns: usize,
    c1: usize,
    cout: usize,
}

fastreg_simd::dispatch! {
    /// One chunk of an SA layer's centres (with their ball-query rows): gather the distinct group rows through
    /// the first layer, run the remaining layers as GEMMs, max-pool into `o`. Compiled for the widest
    /// vector unit (the gather, bias/ReLU and max loops are elementwise).
    fn sa_chunk / sa_chunk_at <S>(s, ctx: &SaCtx, centres: &[[f32; 3]], groups: &[u32], o: &mut [f32], a: &mut [f32], b: &mut [f32], seg: &mut Vec<usize>) -> usize {
        let (ns, c1, cout) = (ctx.ns, ctx.c1, ctx.cout);
        let l0 = &ctx.layer.mlp[0];
        let count = o.len() / cout;
        seg.clear();
        seg.push(0);
        let mut rows = 0;
        let (w0, w1, w2, b0) = (&ctx.wx[0][..c1], &ctx.wx[1][..c1], &ctx.wx[2][..c1], &l0.b[..c1]);
        for c in 0..count {
            let g = &groups[c * ns..(c + 1) * ns];
            let uniq = 1 + g[1..].iter().take_while(|&&x| x != g[0]).count();
            let ctr = centres[c];
            for &n in &g[..uniq] {
                let p = ctx.xyz[n as usize];
                let d = [p[0] - ctr[0], p[1] - ctr[1], p[2] - ctr[2]];
                let row = &mut a[rows * c1..(rows + 1) * c1];
                if ctx.pf.is_empty() {
                    // one input channel: w_f·f is the same single product the precomputation makes
                    let (f, wf) = (ctx.feat[n as usize], &ctx.wf1[..c1]);
                    for oc in 0..c1 {
                        row[oc] = (wf[oc] * f + (w0[oc] * d[0] + w1[oc] * d[1] + w2[oc] * d[2]) + b0[oc]).max(0.0);
                    }
                } else {
                    let prow = &ctx.pf[n as usize * c1..(n as usize + 1) * c1];
                    for oc in 0..c1 {
                        row[oc] = (prow[oc] + (w0[oc] * d[0] + w1[oc] * d[1] + w2[oc] * d[2]) + b0[oc]).max(0.0);
                    }
                }
                rows += 1;
            }
            seg.push(rows);
        }
        let mut width = c1;
        let (mut src, mut dst) = (a, b);
        for l in &ctx.layer.mlp[1..] {
            dense_relu(l, &src[..rows * width], rows, &mut dst[..rows * l.out]);
            width = l.out;
            std::mem::swap(&mut src, &mut dst);
        }
        for k in 0..count {
            let orow = &mut o[k * cout..(k + 1) * cout];
            orow.copy_from_slice(&src[seg[k] * cout..(seg[k] + 1) * cout]);
            for r in seg[k] + 1..seg[k + 1] {
                max_into(s, orow, &src[r * cout..(r + 1) * cout]);
            }
        }
        rows
    }
}

/// `m = max(v, m)` lane by lane (`v` where `v > m`): the max pool's step. Written with the vector
/// operations because the plain loop compiles to masked stores, which are slow on AMD cores.
#[inline(always)]
fn max_into<S: fastreg_simd::Simd>(s: S, m: &mut [f32], v: &[f32]) {
    let n = m.len().min(v.len());
    let mut i = 0;
    while i + S::LANES <= n {
        // SAFETY: i + LANES ≤ n, and both slices hold at least n values.
        unsafe {
            let r = s.max(s.load(v.as_ptr().add(i)), s.load(m.as_ptr().add(i)));
            s.store(m.as_mut_ptr().add(i), r);
        }
        i += S::LANES;
    }
    for (m, v) in m[i..n].iter_mut().zip(&v[i..n]) {
        *m = if *v > *m { *v } else { *m };
    }
}

/// The CUDA `three_nn`: three nearest by f32 d², strict `<` insertion (ties to the lower index).
pub(crate) fn three_nn(q: [f32; 3], pts: &[[f32; 3]]) -> ([usize; 3], [f32; 3]) {
    let (mut b, mut i) = ([1e40f64 as f32; 3], [0usize; 3]);
    let mut best = [f64::INFINITY; 3];
    for (k, p) in pts.iter().enumerate() {
        let d = dist2(q, *p);
        let dd = f64::from(d);
        if dd < best[0] {
            best = [dd, best[0], best[1]];
            b = [d, b[0], b[1]];
            i = [k, i[0], i[1]];
        } else if dd < best[1] {
            best = [best[0], dd, best[1]];
            b = [b[0], d, b[1]];
            i = [i[0], k, i[1]];
        } else if dd < best[2] {
            best[2] = dd;
            b[2] = d;
            i[2] = k;
        }
    }
    (i, b)
}

fn feature_propagation(fp: &[Linear], xyz3: &[[f32; 3]], xyz4: &[[f32; 3]], f3: &[f32], f4: &[f32]) -> Vec<f32> {
    let (c3, c4) = (fp[1].out, fp[0].inp - fp[1].out);
    let n = xyz3.len();
    let cin = c4 + c3;
    let mut x = vec![0f32; n * cin];
    x.par_chunks_mut(cin).enumerate().for_each(|(r, row)| {
        let (ii, d2) = three_nn(xyz3[r], xyz4);
        // w = 1/(√d² + 1e-8), normalised; interp = (w0 f0 + w1 f1) + w2 f2
        let w: [f32; 3] = d2.map(|d| 1.0 / (d.sqrt() + 1e-8));
        let s = (w[0] + w[1]) + w[2];
        let w = w.map(|v| v / s);
        for c in 0..c4 {
            row[c] = (w[0] * f4[ii[0] * c4 + c] + w[1] * f4[ii[1] * c4 + c]) + w[2] * f4[ii[2] * c4 + c];
        }
        row[c4..].copy_from_slice(&f3[r * c3..(r + 1) * c3]);
    });
    // two conv + BN + ReLU layers, 64 rows per task
    let (c0, c1) = (fp[0].out, fp[1].out);
    let mut out = vec![0f32; n * c1];
    out.par_chunks_mut(64 * c1).zip(x.par_chunks(64 * cin)).for_each(|(o, xr)| {
        let rows = xr.len() / cin;
        let mut h = vec![0f32; rows * c0];
        dense_relu(&fp[0], xr, rows, &mut h);
        dense_relu(&fp[1], &h, rows, o);
    });
    for (o, f) in out.iter_mut().zip(f3) {
        *o += f;
    }
    out
}

impl Network {
    /// Encodes one cloud given as positions and intensities (raw metres in the sensor frame; semantics §1:
    /// no normalisation). Clouds with fewer than 6000 points are accepted: FPS then repeats index 0
    /// once every point is taken, exactly as the CUDA kernel does, and the duplicated centres carry
    /// duplicated features. Remove zero padding before calling (see `pipeline`).
    pub fn encode(&self, xyz: &[[f32; 3]], intensity: &[f32]) -> Result<EncoderOutput> {
        fastreg_registration::pool::in_pool(|| {
            if xyz.is_empty() {
                return Err(Error::Input("cannot encode an empty cloud".into()));
            }
            if xyz.len() != intensity.len() {
                return Err(Error::Input(format!("{} positions but {} intensities", xyz.len(), intensity.len())));
            }
            if let Some(i) = xyz.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
                return Err(Error::Input(format!("point {i} has a non-finite coordinate")));
            }
            if let Some(i) = intensity.iter().position(|v| !v.is_finite()) {
                return Err(Error::Input(format!("point {i} has a non-finite intensity")));
            }
            let mut sa_idx = Vec::with_capacity(4);
            let mut sa_feat: Vec<Vec<f32>> = Vec::with_capacity(4);
            let mut xyz_levels: Vec<Vec<[f32; 3]>> = Vec::with_capacity(4);
            let mut cin = 1;
            let mut macs = 0u64;
            let mut times = EncoderTimes::default();
            for (level, layer) in self.sa.iter().enumerate() {
                // each level reads the previous level's centres and features (the input for SA1)
                let (lx, lf) = match (xyz_levels.last(), sa_feat.last()) {
                    (Some(x), Some(f)) => (x.as_slice(), f.as_slice()),
                    _ => (xyz, intensity),
                };
                let SaOutput { idx, centres, feat, macs: m, times: t } = set_abstraction(layer, lx, lf, cin);
                for (dst, v) in [&mut times.fps, &mut times.group, &mut times.mlp, &mut times.level].into_iter().zip(t)
                {
                    if let Some(d) = dst.get_mut(level) {
                        *d = v;
                    }
                }
                macs += m;
                cin = layer.mlp.last().map(|l| l.out).unwrap_or(cin);
                sa_idx.push(idx);
                xyz_levels.push(centres);
                sa_feat.push(feat);
            }
            let sa4_xyz = xyz_levels.pop().unwrap_or_default();
            let keypoints = xyz_levels.pop().unwrap_or_default();
            let t = Instant::now();
            let features = feature_propagation(&self.fp, &keypoints, &sa4_xyz, &sa_feat[2], &sa_feat[3]);
            times.fp = ms_since(t);
            macs += (keypoints.len() * self.fp.iter().map(|l| l.inp * l.out).sum::<usize>()) as u64;
            Ok(EncoderOutput { sa_idx, sa_feat, keypoints, sa4_xyz, features, macs, times })
        })
    }
}
