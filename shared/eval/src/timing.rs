//! `fastreg bench`'s protocol: per-stage times of one pair through the pipeline, after one
//! warm-up iteration, and the encoder's split per level.

use std::time::Instant;

use fastreg_network::FastReg;
use fastreg_registration::PointCloud;

use crate::Result;

/// Mean, median and minimum (ms) of one stage.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Stat {
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub min_ms: f64,
}

fn summary(v: &mut [f64]) -> Stat {
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    Stat {
        mean_ms: mean,
        p50_ms: v.get(v.len() / 2).copied().unwrap_or(f64::NAN),
        min_ms: v.first().copied().unwrap_or(f64::NAN),
    }
}

/// One encoder level's median times (ms): wall, FPS (wall), ball query and MLP (thread time
/// summed over workers).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LevelTimes {
    pub wall_ms: f64,
    pub fps_ms: f64,
    pub ball_query_thread_ms: f64,
    pub mlp_thread_ms: f64,
}

/// What [`bench_pair`] measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PairBench {
    pub iterations: usize,
    /// voxel, encode, self_attention (per cloud), cross_attention, match, ransac, pair_cached (both
    /// clouds encoded), pair_total (as `register` runs it: both clouds prepared and encoded
    /// concurrently).
    pub stages: Vec<(&'static str, Stat)>,
    /// sa1..sa4 and fp.
    pub levels: Vec<(&'static str, LevelTimes)>,
    /// The encoder's multiply-adds per cloud, and its GFLOP/s at the p50 encode time.
    pub encoder_macs: u64,
    pub encoder_gflops: f64,
}

/// Times the pair `src` → `tgt` `iterations` times after one warm-up.
pub fn bench_pair(fr: &FastReg, src: &PointCloud, tgt: &PointCloud, iterations: usize) -> Result<PairBench> {
    let n = iterations.max(1);
    let names =
        ["voxel", "encode", "self_attention", "cross_attention", "match", "ransac", "pair_cached", "pair_total"];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut macs = 0u64;
    // the encoder's split, per level: FPS (wall), ball query and MLP (thread time), level wall
    let mut split: Vec<[Vec<f64>; 4]> = (0..5).map(|_| Default::default()).collect();
    for it in 0..=n {
        let t0 = Instant::now();
        let (vs, vt) = (fr.prepare(src)?, fr.prepare(tgt)?);
        let voxel = t0.elapsed().as_secs_f64() * 1e3 / 2.0;
        let (es, et) = (fr.encode(&vs)?, fr.encode(&vt)?);
        let t1 = Instant::now();
        let r = fr.register_encoded(&es, &et)?;
        let cached = t1.elapsed().as_secs_f64() * 1e3;
        // the whole pair as `register` runs it: both clouds prepared and encoded concurrently
        let t2 = Instant::now();
        fr.register(src, tgt, false)?;
        let total = t2.elapsed().as_secs_f64() * 1e3;
        macs = (es.encoder_macs + et.encoder_macs) / 2;
        if it == 0 {
            continue; // warm-up
        }
        for e in [&es, &et] {
            let t = &e.encoder_times;
            for (l, lv) in split.iter_mut().take(4).enumerate() {
                for (k, v) in [t.fps[l], t.group[l], t.mlp[l], t.level[l]].into_iter().enumerate() {
                    lv[k].push(v);
                }
            }
            split[4][3].push(t.fp);
        }
        let row = [
            voxel,
            (es.encode_ms + et.encode_ms) / 2.0,
            (es.self_attention_ms + et.self_attention_ms) / 2.0,
            r.times.attention,
            r.times.matching,
            r.times.ransac,
            cached,
            total,
        ];
        for (k, v) in row.into_iter().enumerate() {
            t[k].push(v);
        }
    }
    let stages: Vec<(&'static str, Stat)> = names.iter().zip(t.iter_mut()).map(|(n, v)| (*n, summary(v))).collect();
    // encoder throughput: 2 flops per multiply-add over the p50 encode time of one cloud
    let encoder_gflops = 2.0 * macs as f64 / (stages[1].1.p50_ms * 1e-3) / 1e9;
    let med = |v: &mut Vec<f64>| if v.is_empty() { 0.0 } else { summary(v).p50_ms };
    let levels = ["sa1", "sa2", "sa3", "sa4", "fp"]
        .into_iter()
        .zip(split.iter_mut())
        .map(|(name, [f, g, m, w])| {
            (name, LevelTimes { wall_ms: med(w), fps_ms: med(f), ball_query_thread_ms: med(g), mlp_thread_ms: med(m) })
        })
        .collect();
    Ok(PairBench { iterations: n, stages, levels, encoder_macs: macs, encoder_gflops })
}
