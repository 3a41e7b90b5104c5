//! Fleet throughput: an ego against N remote agents on one frame, with and without a feature cache.

use std::time::Instant;

use fastreg_datasets::codd::CoddFile;
use fastreg_datasets::split::Split;
use fastreg_network::FastReg;
use fastreg_registration::voxel::voxel_downsample;
use serde::Serialize;

use crate::{Error, Result, ms};

/// One row of the throughput view.
#[derive(Clone, Debug, Serialize)]
pub struct Throughput {
    /// Remote agents registered against the ego (pairs per frame).
    pub agents: usize,
    pub cached_ms: f64,
    pub recomputed_ms: f64,
    pub cached_pairs_per_s: f64,
    pub recomputed_pairs_per_s: f64,
}

/// With a feature cache every cloud is encoded once and each pair runs only its cross half; without
/// one every pair encodes both of its clouds. On the first frame of the split with 9 vehicles.
pub fn throughput(fr: &FastReg, split: &Split) -> Result<Vec<Throughput>> {
    let mut frame = None;
    for f in &split.files {
        let c = CoddFile::open(f)?;
        if c.vehicles >= 9 {
            frame = Some(c.read_frame(0)?);
            break;
        }
    }
    let Some(clouds) = frame else {
        return Err(Error::Invalid("throughput: no snippet in the split has 9 vehicles".into()));
    };
    let clouds: Vec<_> = clouds.iter().take(9).map(|c| voxel_downsample(c, fr.cfg.voxel)).collect::<Result<_, _>>()?;
    fr.encode(&clouds[0])?; // warm-up
    let mut rows = Vec::new();
    for n in [1usize, 2, 4, 8] {
        let t0 = Instant::now();
        let enc: Vec<_> = clouds[..=n].iter().map(|c| fr.encode(c)).collect::<Result<_, _>>()?;
        for k in 1..=n {
            fr.register_encoded(&enc[0], &enc[k])?;
        }
        let cached = ms(t0);
        let t0 = Instant::now();
        for k in 1..=n {
            let (e0, ek) = (fr.encode(&clouds[0])?, fr.encode(&clouds[k])?);
            fr.register_encoded(&e0, &ek)?;
        }
        let recomputed = ms(t0);
        rows.push(Throughput {
            agents: n,
            cached_ms: cached,
            recomputed_ms: recomputed,
            cached_pairs_per_s: n as f64 / cached * 1e3,
            recomputed_pairs_per_s: n as f64 / recomputed * 1e3,
        });
    }
    Ok(rows)
}
