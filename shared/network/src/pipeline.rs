//! The registration pipeline (semantics §0): voxelise → encode + self attention (per cloud, cacheable) →
//! cross attention → normalise → argmax matches → RANSAC → optional ICP on the voxelised clouds.

use std::time::Instant;

use fastreg_registration::icp::{IcpConfig, IcpResult, icp};
use fastreg_registration::ransac::{RansacConfig, RegistrationResult, ransac};
use fastreg_registration::search::BallGrid;
use fastreg_registration::voxel::{DEFAULT_VOXEL, voxel_downsample};
use fastreg_registration::{KdIndex, NearestSearch, PointCloud, Pose};

use crate::encoder::EncoderTimes;
use crate::fine;
use crate::matching::{argmax_matches, l2_normalise};
use crate::model::AttentionMode;
use crate::{Network, Result};

/// One cloud after the per-cloud half of the network: keypoints and self-attended features. This is
/// what a fleet caches and reuses for every pair the cloud takes part in.
#[derive(Clone, Debug, PartialEq)]
pub struct EncodedCloud {
    /// The K keypoints (512 in the official network, `Network::with_keypoints`) in the cloud's sensor
    /// frame (m).
    pub keypoints: Vec<[f32; 3]>,
    /// `K × 128` features after the self-attention layer (not yet normalised).
    pub features: Vec<f32>,
    /// Milliseconds spent in the encoder and in self attention.
    pub encode_ms: f64,
    pub self_attention_ms: f64,
    /// Multiply-adds of the encoder for this cloud.
    pub encoder_macs: u64,
    /// The encoder's per-level split of `encode_ms`.
    pub encoder_times: EncoderTimes,
}

/// Per-stage wall time of one pair (ms).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub voxel: f64,
    pub encode: f64,
    pub attention: f64,
    pub matching: f64,
    pub ransac: f64,
    pub icp: f64,
}

impl StageTimes {
    pub fn total(&self) -> f64 {
        self.voxel + self.encode + self.attention + self.matching + self.ransac + self.icp
    }
}

/// The outcome of registering one pair.
#[derive(Clone, Debug)]
pub struct PairResult {
    /// The final estimate (ICP-refined when ICP ran).
    pub target_from_source: Pose,
    pub ransac: RegistrationResult,
    pub icp: Option<IcpResult>,
    /// `matches[i]`: the target keypoint matched to source keypoint i ([`NO_MATCH`] where coarse to
    /// fine found no target keypoint near it).
    pub matches: Vec<u32>,
    /// Per-stage times; stages of the two clouds run concurrently and are summed here.
    pub times: StageTimes,
    /// Wall time of the whole call (ms).
    pub wall_ms: f64,
    /// Coarse to fine found too little support and the dense pair half ran ([`DENSE_BELOW`]).
    pub fell_back: bool,
}

/// How the pair half turns two encoded clouds into correspondences (semantics §11).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PairMatching {
    /// The official: cross attention and the similarity over all K keypoints (K² work).
    Dense,
    /// Coarse to fine. The dense pair half runs on the first `coarse` keypoints of each cloud (FPS
    /// order, so an even subsample). Then, under that estimate, cross attention takes each source
    /// keypoint's edges among the target keypoints within `attention` m of where it maps, every
    /// source keypoint is matched to its most similar target keypoint within `radius` m, and RANSAC
    /// runs on those; a second pass repeats the matching within `radius / 2` of the new estimate.
    CoarseToFine { coarse: usize, radius: f32, attention: f32 },
}

/// The default pair matching: coarse to fine from 512 keypoints (docs/RESULTS.md, "Coarse-to-fine
/// pair matching").
pub const DEFAULT_MATCHING: PairMatching = PairMatching::CoarseToFine { coarse: 512, radius: 5.0, attention: 4.0 };

impl PairMatching {
    /// `dense` or `c2f:COARSE:RADIUS:ATTENTION` (e.g. `c2f:512:5:4`).
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        if s == "dense" {
            return Ok(Self::Dense);
        }
        let bad = || format!("`{s}`: expected `dense` or `c2f:COARSE:RADIUS:ATTENTION` (e.g. `c2f:512:5:4`)");
        let v: Vec<&str> = s.strip_prefix("c2f:").ok_or_else(bad)?.split(':').collect();
        let [c, r, a] = v.as_slice() else { return Err(bad()) };
        let coarse: usize = c.parse().map_err(|_| bad())?;
        let (radius, attention): (f32, f32) = (r.parse().map_err(|_| bad())?, a.parse().map_err(|_| bad())?);
        let metres = |x: f32| x.is_finite() && x > 0.0 && x <= 50.0;
        if !(64..=2048).contains(&coarse) || !coarse.is_multiple_of(2) || !metres(radius) || !metres(attention) {
            return Err(format!("`{s}`: COARSE must be even in 64..=2048, RADIUS and ATTENTION in (0, 50] m"));
        }
        Ok(Self::CoarseToFine { coarse, radius, attention })
    }
}

impl std::fmt::Display for PairMatching {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Dense => f.write_str("dense"),
            Self::CoarseToFine { coarse, radius, attention } => write!(f, "c2f:{coarse}:{radius}:{attention}"),
        }
    }
}

/// Pipeline settings; defaults are the paper's.
#[derive(Clone, Debug, PartialEq)]
pub struct FastRegConfig {
    /// Voxel size (m) applied before encoding.
    pub voxel: f64,
    pub ransac: RansacConfig,
    /// ICP refinement ("FastReg + ICP"): official point-to-point, 0.5 m, 10 iterations.
    pub icp: IcpConfig,
    /// Dense (the official) or coarse to fine (the default).
    pub matching: PairMatching,
}

impl Default for FastRegConfig {
    fn default() -> Self {
        Self {
            voxel: DEFAULT_VOXEL,
            ransac: RansacConfig::default(),
            icp: IcpConfig::default(),
            matching: DEFAULT_MATCHING,
        }
    }
}

#[derive(Clone, Debug)]
pub struct FastReg {
    pub net: Network,
    pub cfg: FastRegConfig,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// `PairResult::matches` of a source keypoint with no match.
pub const NO_MATCH: u32 = u32::MAX;

/// The neighbours of each row closer than `r` (d² < r²).
fn filter_within(mut near: Vec<Vec<(usize, f32)>>, r: f32) -> Vec<Vec<(usize, f32)>> {
    let r2 = r * r;
    for row in &mut near {
        row.retain(|x| x.1 < r2);
    }
    near
}

const D: usize = crate::weights::FEATURE_DIM;

/// Edges per source keypoint in the fine cross attention (the dense layer's 32 cost more and gained
/// nothing on the validation towns; docs/RESULTS.md, "The cost frontier").
pub const FINE_EDGES: usize = 12;

/// Coarse to fine falls back to the dense pair half when its fine RANSAC keeps fewer inliers than
/// this share of the source keypoints (82 of 2048). On the validation towns both pairs it failed had
/// fewer (66 and 68), and 9 of 600 pairs fall back (docs/RESULTS.md, "The cost frontier").
pub const DENSE_BELOW: f64 = 0.04;

/// What the fine half found, and its times (ms).
struct Fine {
    attention_ms: f64,
    matching_ms: f64,
    ransac_ms: f64,
    fit: Option<(RegistrationResult, Vec<(u32, u32)>)>,
}

/// The fewest distinct voxels a cloud may have for registration (a lidar sweep has thousands).
pub const MIN_VOXELS: usize = 100;

/// Whether the encoder can use a voxelised cloud: at least [`MIN_VOXELS`] voxels, not a line or a
/// point, within the search's range. A handful of voxels would be sampled over and over into
/// "keypoints" that match themselves; the fleet's encoder drops such a cloud.
pub fn check_encodable(voxelised: &PointCloud) -> fastreg_registration::Result<()> {
    voxelised.check_registrable(MIN_VOXELS)
}

impl FastReg {
    pub fn new(net: Network, cfg: FastRegConfig) -> Self {
        Self { net, cfg }
    }

    /// Removes `(0,0,0,0)` padding rows and voxelises. The official loader keeps the padding, which
    /// becomes one voxel at the origin (semantics §10.5); dropping it is the documented deviation.
    pub fn prepare(&self, cloud: &PointCloud) -> Result<PointCloud> {
        // copy only when something must go (a raw scan is megabytes)
        let v = if cloud.points.iter().all(|p| p.is_finite() && *p != fastreg_registration::Point::default()) {
            voxel_downsample(cloud, self.cfg.voxel)?
        } else {
            let mut c = cloud.clone();
            c.strip_zero_padding();
            c.retain_finite();
            voxel_downsample(&c, self.cfg.voxel)?
        };
        check_encodable(&v)?;
        Ok(v)
    }

    /// Encoder + self attention of one voxelised cloud.
    pub fn encode(&self, voxelised: &PointCloud) -> Result<EncodedCloud> {
        fastreg_registration::pool::in_pool(|| {
            let t = Instant::now();
            let xyz = voxelised.xyz();
            let inten: Vec<f32> = voxelised.points.iter().map(|p| p.intensity).collect();
            let enc = self.net.encode(&xyz, &inten)?;
            let encode_ms = ms(t);
            let t = Instant::now();
            let features = self.net.self_attention(&enc.keypoints, &enc.features);
            Ok(EncodedCloud {
                keypoints: enc.keypoints,
                features,
                encode_ms,
                self_attention_ms: ms(t),
                encoder_macs: enc.macs,
                encoder_times: enc.times,
            })
        })
    }

    /// The pair half: cross attention, matching and RANSAC on two encoded clouds.
    pub fn register_encoded(&self, src: &EncodedCloud, tgt: &EncodedCloud) -> Result<PairResult> {
        match self.cfg.matching {
            PairMatching::CoarseToFine { coarse, radius, attention }
                if coarse < src.keypoints.len().min(tgt.keypoints.len())
                    && self.net.attention == AttentionMode::OneWay =>
            {
                self.coarse_to_fine(src, tgt, coarse, radius, attention)
            }
            _ => self.register_dense(&src.keypoints, &src.features, &tgt.keypoints, &tgt.features),
        }
    }

    /// [`PairMatching::CoarseToFine`] (semantics §11).
    fn coarse_to_fine(
        &self,
        src: &EncodedCloud,
        tgt: &EncodedCloud,
        coarse: usize,
        radius: f32,
        attention: f32,
    ) -> Result<PairResult> {
        fastreg_registration::pool::in_pool(|| {
            let mut r = self.register_dense(
                &src.keypoints[..coarse],
                &src.features[..coarse * D],
                &tgt.keypoints[..coarse],
                &tgt.features[..coarse * D],
            )?;
            let t = Instant::now();
            let reach = radius.max(attention);
            // a grid of cell `reach` answers each neighbourhood from 3 × 3 columns; a cloud too
            // spread out for one falls back to the k-d tree
            let fine = match BallGrid::new(&tgt.keypoints, reach) {
                Some(g) => self.fine(&g, src, tgt, &r.target_from_source, radius, attention, t),
                None => self.fine(&KdIndex::new(&tgt.keypoints), src, tgt, &r.target_from_source, radius, attention, t),
            }?;
            let Fine { attention_ms, matching_ms, ransac_ms, fit } = fine;
            r.times.attention += attention_ms;
            r.times.matching += matching_ms;
            r.times.ransac += ransac_ms;
            // too little fine support (a wrong coarse estimate leaves few keypoints agreeing): the
            // dense pair half decides
            let support = fit.as_ref().map_or(0, |(f, _)| f.inliers);
            if (support as f64) < DENSE_BELOW * src.keypoints.len() as f64 {
                let mut d = self.register_dense(&src.keypoints, &src.features, &tgt.keypoints, &tgt.features)?;
                d.times.attention += r.times.attention;
                d.times.matching += r.times.matching;
                d.times.ransac += r.times.ransac;
                d.wall_ms = d.times.attention + d.times.matching + d.times.ransac;
                d.fell_back = true;
                return Ok(d);
            }
            if let Some((fit, pairs)) = fit {
                let mut matches = vec![NO_MATCH; src.keypoints.len()];
                for (i, j) in pairs {
                    matches[i as usize] = j;
                }
                r.target_from_source = fit.target_from_source;
                r.ransac = fit;
                r.matches = matches;
            }
            r.wall_ms = r.times.attention + r.times.matching + r.times.ransac;
            Ok(r)
        })
    }

    /// The fine half of [`PairMatching::CoarseToFine`] under `coarse` (`t`: when it started, for
    /// the index build's share of the attention time).
    #[allow(clippy::too_many_arguments)]
    fn fine(
        &self,
        index: &impl NearestSearch,
        src: &EncodedCloud,
        tgt: &EncodedCloud,
        coarse: &Pose,
        radius: f32,
        attention: f32,
        t: Instant,
    ) -> Result<Fine> {
        let reach = radius.max(attention);
        let near = fine::neighbourhoods(index, &src.keypoints, coarse, reach);
        let knn = fine::gated_knn(&src.features, &tgt.features, &near, attention, FINE_EDGES);
        let ft = l2_normalise(&fine::gated_cross_attention(&self.net.conv2, &tgt.features, &src.features, &knn));
        // a source node receives no message: its output is x + BN(0) (semantics §2)
        let fs = l2_normalise(&self.net.conv2.unreached(&src.features));
        let mut out = Fine { attention_ms: ms(t), matching_ms: 0.0, ransac_ms: 0.0, fit: None };
        let mut pose = *coarse;
        let mut near = Some(near);
        for rad in [radius, radius / 2.0] {
            let t = Instant::now();
            let within = match near.take() {
                Some(n) if rad == reach => n,
                _ => fine::neighbourhoods(index, &src.keypoints, &pose, rad),
            };
            let pairs = fine::gated_matches(&fs, &ft, &filter_within(within, rad));
            out.matching_ms += ms(t);
            if pairs.len() < 3 {
                break;
            }
            let t = Instant::now();
            let s_pts: Vec<[f32; 3]> = pairs.iter().map(|&(i, _)| src.keypoints[i as usize]).collect();
            let t_pts: Vec<[f32; 3]> = pairs.iter().map(|&(_, j)| tgt.keypoints[j as usize]).collect();
            let fit = ransac(&s_pts, &t_pts, &self.cfg.ransac)?;
            out.ransac_ms += ms(t);
            pose = fit.target_from_source;
            out.fit = Some((fit, pairs));
        }
        Ok(out)
    }

    /// The dense pair half on keypoints and self-attended features (`n × 128` each side).
    fn register_dense(
        &self,
        src_kp: &[[f32; 3]],
        src_f: &[f32],
        tgt_kp: &[[f32; 3]],
        tgt_f: &[f32],
    ) -> Result<PairResult> {
        fastreg_registration::pool::in_pool(|| {
            let t = Instant::now();
            let cross = self.net.cross_attention(src_f, tgt_f);
            let attention = ms(t);
            let t = Instant::now();
            let (matches, _) = argmax_matches(&l2_normalise(&cross.src), &l2_normalise(&cross.tgt));
            let matched: Vec<[f32; 3]> = matches.iter().map(|&j| tgt_kp[j as usize]).collect();
            let matching = ms(t);
            let t = Instant::now();
            let r = ransac(src_kp, &matched, &self.cfg.ransac)?;
            let ransac_ms = ms(t);
            Ok(PairResult {
                target_from_source: r.target_from_source,
                ransac: r,
                icp: None,
                matches,
                times: StageTimes { attention, matching, ransac: ransac_ms, ..Default::default() },
                wall_ms: attention + matching + ransac_ms,
                fell_back: false,
            })
        })
    }

    /// The whole pipeline from raw clouds; `with_icp` refines on the voxelised clouds.
    pub fn register(&self, src: &PointCloud, tgt: &PointCloud, with_icp: bool) -> Result<PairResult> {
        Ok(self.register_keeping_voxels(src, tgt, with_icp)?.result)
    }

    /// [`register`](Self::register), also returning the two voxelised clouds (for evaluation: the
    /// overlap ratio is measured on them) and their keypoints, so callers do not voxelise again.
    pub fn register_keeping_voxels(&self, src: &PointCloud, tgt: &PointCloud, with_icp: bool) -> Result<KeptPair> {
        fastreg_registration::pool::in_pool(|| {
            let wall = Instant::now();
            // The two clouds are independent until cross attention: prepare and encode them side by side.
            let one = |c: &PointCloud| -> Result<(PointCloud, f64, EncodedCloud)> {
                let t = Instant::now();
                let v = self.prepare(c)?;
                let voxel = ms(t);
                let e = self.encode(&v)?;
                Ok((v, voxel, e))
            };
            let (a, b) = rayon::join(|| one(src), || one(tgt));
            let ((vs, vox_s, es), (vt, vox_t, et)) = (a?, b?);
            let voxel = vox_s + vox_t;
            let mut r = self.register_encoded(&es, &et)?;
            r.times.voxel = voxel;
            r.times.encode = es.encode_ms + et.encode_ms;
            r.times.attention += es.self_attention_ms + et.self_attention_ms;
            if with_icp {
                let t = Instant::now();
                let res = icp(&vs.xyz(), &KdIndex::new(&vt.xyz()), &r.target_from_source, &self.cfg.icp)?;
                r.times.icp = ms(t);
                r.target_from_source = res.target_from_source;
                r.icp = Some(res);
            }
            r.wall_ms = ms(wall);
            Ok(KeptPair {
                result: r,
                source_voxels: vs,
                target_voxels: vt,
                source_keypoints: es.keypoints,
                target_keypoints: et.keypoints,
            })
        })
    }
}

/// A pair's result with what the pipeline made on the way: both voxelised clouds and keypoints.
#[derive(Clone, Debug)]
pub struct KeptPair {
    pub result: PairResult,
    pub source_voxels: PointCloud,
    pub target_voxels: PointCloud,
    pub source_keypoints: Vec<[f32; 3]>,
    pub target_keypoints: Vec<[f32; 3]>,
}

impl PairResult {
    /// The RANSAC inliers as (source keypoint, target keypoint): the matches within `kappa` (m)
    /// under the RANSAC estimate (semantics §4).
    pub fn inlier_pairs(&self, source: &[[f32; 3]], target: &[[f32; 3]], kappa: f64) -> Vec<([f32; 3], [f32; 3])> {
        let t = &self.ransac.target_from_source;
        self.matches
            .iter()
            .enumerate()
            .filter_map(|(i, &j)| {
                let (s, q) = (source.get(i)?, target.get(j as usize)?);
                let p = t * nalgebra::Point3::new(f64::from(s[0]), f64::from(s[1]), f64::from(s[2]));
                let d2 =
                    (p.x - f64::from(q[0])).powi(2) + (p.y - f64::from(q[1])).powi(2) + (p.z - f64::from(q[2])).powi(2);
                (d2 <= kappa * kappa).then_some((*s, *q))
            })
            .collect()
    }
}
