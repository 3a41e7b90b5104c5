//! The paper's evaluation (semantics §6, Table II) on a CODD-layout split, for FastReg, FastReg + ICP,
//! FastReg without attention (given its weights), FastReg through the vehicle link's float16 wire,
//! FastReg at other pair matchings, and ICP from identity.
//!
//! Per pair: TE, RE, success (TE < 0.6 m and RE < 5°), one-sided overlap on the voxelised clouds and
//! the time of every stage, data loading and voxelisation excluded (as the paper times it).

use std::path::Path;
use std::time::Instant;

use fastreg_datasets::split::{Reader, Split};
use fastreg_messages::wire::{self, Precision};
use fastreg_network::pipeline::{FastRegConfig, PairMatching};
use fastreg_network::{Centres, EncodedCloud, FastReg, Network};
use fastreg_registration::metrics::{
    OVERLAP_GAMMA, is_success, overlap_ratio_indexed, rotation_error_deg, translation_error,
};
use fastreg_registration::{IcpConfig, KdIndex, Pose, icp};
use serde::{Serialize, Serializer};

pub mod cross;
mod summary;
mod throughput;
pub mod timing;

pub use summary::{BUCKETS, Summary, mean_std, summarise};
pub use throughput::{Throughput, throughput};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Network(#[from] fastreg_network::Error),
    #[error(transparent)]
    Registration(#[from] fastreg_registration::Error),
    #[error(transparent)]
    Dataset(#[from] fastreg_datasets::Error),
    #[error("the vehicle link's wire: {0}")]
    Wire(#[from] wire::WireError),
    #[error("weights {path}: {source}")]
    Weights { path: std::path::PathBuf, source: fastreg_network::Error },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An evaluated method; its name (`Display`) is the `method` column of the records.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// The pipeline at the chosen matching.
    FastReg,
    /// FastReg refined by point-to-point ICP.
    FastRegIcp,
    /// The variant trained without attention ("FastReg − Att").
    FastRegNoAtt,
    /// The source's keypoints and features sent through the link's float16 wire before matching.
    FastRegF16Link,
    /// FastReg at another pair matching, on the same encodings.
    FastRegAt(PairMatching),
    /// ICP from identity.
    Icp,
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name: std::borrow::Cow<'_, str> = match self {
            Method::FastReg => "fastreg".into(),
            Method::FastRegIcp => "fastreg+icp".into(),
            Method::FastRegNoAtt => "fastreg-att".into(),
            Method::FastRegF16Link => "fastreg-f16link".into(),
            Method::FastRegAt(m) => format!("fastreg@{m}").into(),
            Method::Icp => "icp".into(),
        };
        f.pad(&name) // honours the table's widths
    }
}

impl Serialize for Method {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// Which pair of a split a record is of: its index, its file, frame and agents, and their distance.
#[derive(Clone, Debug, Serialize)]
pub struct PairId {
    pub pair: usize,
    pub file: String,
    pub frame: usize,
    pub source: usize,
    pub target: usize,
    pub distance_m: f64,
}

impl PairId {
    /// The CSV columns of [`PairId::csv`].
    pub const CSV_HEADER: &'static str = "pair,file,frame,source,target,distance_m";

    /// Pair `k` of `split` with its identity, or an error naming it when `k` is out of range.
    pub fn of(split: &Split, k: usize) -> Result<(Self, &fastreg_datasets::codd::Pair)> {
        let Some((fi, p)) = split.pairs.get(k) else {
            return Err(Error::Invalid(format!("pair {k} of a split of {}", split.pairs.len())));
        };
        let file = split.files[*fi].file_name().and_then(|f| f.to_str()).unwrap_or("?").to_string();
        let id = Self { pair: k, file, frame: p.frame, source: p.source, target: p.target, distance_m: p.distance };
        Ok((id, p))
    }

    /// The identity as CSV cells, in the order of [`PairId::CSV_HEADER`].
    pub fn csv(&self) -> String {
        format!("{},{},{},{},{},{:.3}", self.pair, self.file, self.frame, self.source, self.target, self.distance_m)
    }
}

/// One method's outcome on one pair.
#[derive(Clone, Debug, Serialize)]
pub struct Record {
    #[serde(flatten)]
    pub id: PairId,
    pub overlap: f64,
    pub method: Method,
    pub te_m: f64,
    pub re_deg: f64,
    pub success: bool,
    /// Encoder + self attention of both clouds, pair half (cross attention, matching, RANSAC), ICP.
    pub encode_ms: f64,
    pub pair_ms: f64,
    pub icp_ms: f64,
    pub total_ms: f64,
}

/// One pair's clouds and FastReg's estimate, for a bird's-eye view.
#[derive(Clone, Debug)]
pub struct PairView {
    pub pair: usize,
    pub source: Vec<[f32; 3]>,
    pub target: Vec<[f32; 3]>,
    pub target_from_source: Pose,
    pub estimate: Pose,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Loads weights into a pipeline with the paper's settings at a density (`--keypoints`).
pub fn pipeline(path: &Path, density: Centres, seed: u64) -> Result<FastReg> {
    let net = Network::load(path)
        .and_then(|n| n.with_density(density))
        .map_err(|source| Error::Weights { path: path.to_path_buf(), source })?;
    let mut cfg = FastRegConfig::default();
    cfg.ransac.seed = seed;
    Ok(FastReg::new(net, cfg))
}

/// `take` pair indices evenly spread over a split of `n` (all of them for `take` 0).
pub fn spread(n: usize, take: usize) -> Vec<usize> {
    let take = if take == 0 { n } else { take.min(n) };
    (0..take).map(|i| i * n / take).collect()
}

/// The methods and their pipelines.
#[derive(Debug)]
pub struct Protocol {
    /// FastReg at its matching (also FastReg + ICP's start, and the f16 link's pipeline).
    pub main: FastReg,
    /// Weights without attention, evaluated as [`Method::FastRegNoAtt`].
    pub no_att: Option<FastReg>,
    pub link_f16: bool,
    /// Other matchings, each on the main pipeline's encodings.
    pub also_matching: Vec<(PairMatching, FastReg)>,
    pub icp_baseline: bool,
    pub icp: IcpConfig,
}

impl Protocol {
    /// The main pipeline with every optional method off but the ICP baseline.
    pub fn new(main: FastReg) -> Self {
        Self {
            main,
            no_att: None,
            link_f16: false,
            also_matching: Vec::new(),
            icp_baseline: true,
            icp: IcpConfig::default(),
        }
    }

    /// Adds `matching` as a method on the main pipeline's encodings.
    pub fn also(&mut self, matching: PairMatching) {
        let mut fr = self.main.clone();
        fr.cfg.matching = matching;
        self.also_matching.push((matching, fr));
    }

    /// The methods, in the order their records come per pair's summary.
    pub fn methods(&self) -> Vec<Method> {
        let mut m = vec![Method::FastReg, Method::FastRegIcp];
        if self.no_att.is_some() {
            m.push(Method::FastRegNoAtt);
        }
        if self.link_f16 {
            m.push(Method::FastRegF16Link);
        }
        m.extend(self.also_matching.iter().map(|(a, _)| Method::FastRegAt(*a)));
        if self.icp_baseline {
            m.push(Method::Icp);
        }
        m
    }

    /// One untimed pair warms caches and the thread pool (the paper drops its first two batches).
    pub fn warm_up(&self, reader: &mut Reader<'_>, k: usize) -> Result<()> {
        let (s, t, _) = reader.clouds(k)?;
        self.main.encode(&s)?;
        self.main.encode(&t)?;
        Ok(())
    }

    /// Every method on pair `k` of `split`: one record each, and FastReg's view of the pair.
    pub fn pair(&self, split: &Split, reader: &mut Reader<'_>, k: usize) -> Result<(Vec<Record>, PairView)> {
        let (s, t, gt) = reader.clouds(k)?;
        let (id, _) = PairId::of(split, k)?;
        let (sx, tx) = (s.xyz(), t.xyz());
        // one target index per pair: the overlap (untimed) and both ICP methods (each charged its build)
        let t0 = Instant::now();
        let index = KdIndex::new(&tx);
        let index_ms = ms(t0);
        let overlap = overlap_ratio_indexed(&sx, &index, &gt, OVERLAP_GAMMA);
        let rec = |method: Method, est: &Pose, enc: f64, pair: f64, icp_ms: f64| {
            let (te, re) = (translation_error(est, &gt), rotation_error_deg(est, &gt));
            Record {
                id: id.clone(),
                overlap,
                method,
                te_m: te,
                re_deg: re,
                success: is_success(te, re),
                encode_ms: enc,
                pair_ms: pair,
                icp_ms,
                total_ms: enc + pair + icp_ms,
            }
        };
        let encode_both = |fr: &FastReg| -> Result<(EncodedCloud, EncodedCloud, f64)> {
            let t0 = Instant::now();
            let (es, et) = rayon::join(|| fr.encode(&s), || fr.encode(&t));
            Ok((es?, et?, ms(t0)))
        };
        let mut records = Vec::new();
        let (es, et, enc) = encode_both(&self.main)?;
        let t0 = Instant::now();
        let est = self.main.register_encoded(&es, &et)?.target_from_source;
        let pair = ms(t0);
        records.push(rec(Method::FastReg, &est, enc, pair, 0.0));
        if self.link_f16 {
            let flat: Vec<f32> = es.keypoints.iter().flatten().copied().collect();
            let (xyz, features) = wire::through_wire(&flat, &es.features, Precision::F16)?;
            let remote = EncodedCloud {
                keypoints: xyz.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                features,
                ..es.clone()
            };
            let t0 = Instant::now();
            let e = self.main.register_encoded(&remote, &et)?.target_from_source;
            records.push(rec(Method::FastRegF16Link, &e, enc, ms(t0), 0.0));
        }
        for (m, fr) in &self.also_matching {
            let t0 = Instant::now();
            let e = fr.register_encoded(&es, &et)?.target_from_source;
            records.push(rec(Method::FastRegAt(*m), &e, enc, ms(t0), 0.0));
        }
        let t0 = Instant::now();
        let refined = icp(&sx, &index, &est, &self.icp)?;
        records.push(rec(Method::FastRegIcp, &refined.target_from_source, enc, pair, index_ms + ms(t0)));
        if let Some(fr) = &self.no_att {
            let (es, et, enc) = encode_both(fr)?;
            let t0 = Instant::now();
            let e = fr.register_encoded(&es, &et)?.target_from_source;
            records.push(rec(Method::FastRegNoAtt, &e, enc, ms(t0), 0.0));
        }
        if self.icp_baseline {
            let t0 = Instant::now();
            let r = icp(&sx, &index, &Pose::identity(), &self.icp)?;
            records.push(rec(Method::Icp, &r.target_from_source, 0.0, 0.0, index_ms + ms(t0)));
        }
        let view = PairView { pair: k, source: sx, target: tx, target_from_source: gt, estimate: est };
        Ok((records, view))
    }
}

#[cfg(test)]
mod tests;
