//! The registration pipeline (semantics §0): voxelise → encode + self attention (per cloud, cacheable) →
//! cross attention → normalise → argmax matches → RANSAC → optional ICP on the voxelised clouds.

use std::time::Instant;

use fastreg_registration::icp::{IcpConfig, IcpResult, icp};
use fastreg_registration::ransac::{RansacConfig, RegistrationResult, ransac};
use fastreg_registration::voxel::{DEFAULT_VOXEL, voxel_downsample};
use fastreg_registration::{KdIndex, PointCloud, Pose};

use crate::encoder::EncoderTimes;
use crate::matching::{argmax_matches, l2_normalise};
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
    /// `matches[i]`: the target keypoint matched to source keypoint i.
    pub matches: Vec<u32>,
    /// Per-stage times; stages of the two clouds run concurrently and are summed here.
    pub times: StageTimes,
    /// Wall time of the whole call (ms).
    pub wall_ms: f64,
}

/// Pipeline settings; defaults are the paper's.
#[derive(Clone, Debug, PartialEq)]
pub struct FastRegConfig {
    /// Voxel size (m) applied before encoding.
    pub voxel: f64,
    pub ransac: RansacConfig,
    /// ICP refinement ("FastReg + ICP"): official point-to-point, 0.5 m, 10 iterations.
    pub icp: IcpConfig,
}

impl Default for FastRegConfig {
    fn default() -> Self {
        Self { voxel: DEFAULT_VOXEL, ransac: RansacConfig::default(), icp: IcpConfig::default() }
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

/// The fewest distinct voxels a cloud may have for registration (a lidar sweep has thousands).
pub const MIN_VOXELS: usize = 100;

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
        // a handful of voxels would be sampled over and over into "keypoints" that match themselves
        v.check_registrable(MIN_VOXELS)?;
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
        fastreg_registration::pool::in_pool(|| {
            let t = Instant::now();
            let cross = self.net.cross_attention(&src.features, &tgt.features);
            let attention = ms(t);
            let t = Instant::now();
            let (matches, _) = argmax_matches(&l2_normalise(&cross.src), &l2_normalise(&cross.tgt));
            let matched: Vec<[f32; 3]> = matches.iter().map(|&j| tgt.keypoints[j as usize]).collect();
            let matching = ms(t);
            let t = Instant::now();
            let r = ransac(&src.keypoints, &matched, &self.cfg.ransac)?;
            let ransac_ms = ms(t);
            Ok(PairResult {
                target_from_source: r.target_from_source,
                ransac: r,
                icp: None,
                matches,
                times: StageTimes { attention, matching, ransac: ransac_ms, ..Default::default() },
                wall_ms: attention + matching + ransac_ms,
            })
        })
    }

    /// The whole pipeline from raw clouds; `with_icp` refines on the voxelised clouds.
    pub fn register(&self, src: &PointCloud, tgt: &PointCloud, with_icp: bool) -> Result<PairResult> {
        Ok(self.register_keeping_voxels(src, tgt, with_icp)?.0)
    }

    /// [`register`](Self::register), also returning the two voxelised clouds (for evaluation: the
    /// overlap ratio is measured on them), so callers do not voxelise again.
    pub fn register_keeping_voxels(
        &self,
        src: &PointCloud,
        tgt: &PointCloud,
        with_icp: bool,
    ) -> Result<(PairResult, PointCloud, PointCloud)> {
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
            Ok((r, vs, vt))
        })
    }
}
