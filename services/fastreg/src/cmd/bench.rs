use std::time::Instant;

use anyhow::Result;
use fastreg_registration::io;
use serde_json::json;

use super::register::load;
use crate::cli::BenchArgs;

fn summary(v: &mut [f64]) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    (mean, v[v.len() / 2], v[0])
}

pub fn run(a: &BenchArgs) -> Result<()> {
    let fr = load(a.weights.as_deref())?;
    let (src, _) = io::read(&a.source)?;
    let (tgt, _) = io::read(&a.target)?;
    let n = a.iterations.max(1);
    let names =
        ["voxel", "encode", "self_attention", "cross_attention", "match", "ransac", "pair_cached", "pair_total"];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut macs = 0u64;
    for it in 0..=n {
        let t0 = Instant::now();
        let (vs, vt) = (fr.prepare(&src)?, fr.prepare(&tgt)?);
        let voxel = t0.elapsed().as_secs_f64() * 1e3 / 2.0;
        let (es, et) = (fr.encode(&vs)?, fr.encode(&vt)?);
        let t1 = Instant::now();
        let r = fr.register_encoded(&es, &et)?;
        let cached = t1.elapsed().as_secs_f64() * 1e3;
        // the whole pair as `register` runs it: both clouds prepared and encoded concurrently
        let t2 = Instant::now();
        fr.register(&src, &tgt, false)?;
        let total = t2.elapsed().as_secs_f64() * 1e3;
        macs = (es.encoder_macs + et.encoder_macs) / 2;
        if it == 0 {
            continue; // warm-up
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
    let rows: Vec<(&str, (f64, f64, f64))> = names.iter().zip(t.iter_mut()).map(|(n, v)| (*n, summary(v))).collect();
    // encoder throughput: 2 flops per multiply-add over the p50 encode time of one cloud
    let gflops = 2.0 * macs as f64 / (rows[1].1.1 * 1e-3) / 1e9;
    if a.json {
        let v: serde_json::Map<String, serde_json::Value> = rows
            .iter()
            .map(|(k, (mean, p50, min))| (k.to_string(), json!({"mean_ms": mean, "p50_ms": p50, "min_ms": min})))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"iterations": n, "threads": rayon_threads(), "stages": v}))?
        );
    } else {
        println!("{n} iterations, {} threads (per cloud for voxel/encode/self attention)", rayon_threads());
        println!("{:<16} {:>9} {:>9} {:>9}", "stage", "mean ms", "p50 ms", "min ms");
        for (k, (mean, p50, min)) in rows {
            println!("{k:<16} {mean:>9.2} {p50:>9.2} {min:>9.2}");
        }
        println!("encoder: {:.3} G multiply-adds per cloud, {gflops:.1} GFLOP/s at the p50 time", macs as f64 / 1e9);
    }
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
