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
    let mut fr = load(a.pipeline.weights.as_deref(), a.pipeline.keypoints)?;
    fr.cfg.matching = a.pipeline.matching;
    let (src, _) = io::read(&a.source)?;
    let (tgt, _) = io::read(&a.target)?;
    let n = a.iterations.max(1);
    let names =
        ["voxel", "encode", "self_attention", "cross_attention", "match", "ransac", "pair_cached", "pair_total"];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut macs = 0u64;
    // the encoder's split, per level: FPS (wall), ball query and MLP (thread time), level wall
    let mut split: Vec<[Vec<f64>; 4]> = (0..5).map(|_| Default::default()).collect();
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
    let rows: Vec<(&str, (f64, f64, f64))> = names.iter().zip(t.iter_mut()).map(|(n, v)| (*n, summary(v))).collect();
    // encoder throughput: 2 flops per multiply-add over the p50 encode time of one cloud
    let gflops = 2.0 * macs as f64 / (rows[1].1.1 * 1e-3) / 1e9;
    let med = |v: &mut Vec<f64>| if v.is_empty() { 0.0 } else { summary(v).1 };
    let levels = ["sa1", "sa2", "sa3", "sa4", "fp"];
    let split: Vec<(&str, [f64; 4])> = levels
        .iter()
        .zip(split.iter_mut())
        .map(|(name, [f, g, m, w])| (*name, [med(f), med(g), med(m), med(w)]))
        .collect();
    if a.json {
        let enc: serde_json::Map<String, serde_json::Value> = split
            .iter()
            .map(|(k, [f, g, m, w])| {
                (k.to_string(), json!({"wall_ms": w, "fps_ms": f, "ball_query_thread_ms": g, "mlp_thread_ms": m}))
            })
            .collect();
        let v: serde_json::Map<String, serde_json::Value> = rows
            .iter()
            .map(|(k, (mean, p50, min))| (k.to_string(), json!({"mean_ms": mean, "p50_ms": p50, "min_ms": min})))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"iterations": n, "threads": rayon_threads(), "matching": a.pipeline.matching.to_string(), "runtime": super::info::runtime(), "stages": v, "encoder_levels": enc})
            )?
        );
    } else {
        println!("{}", super::info::runtime_line());
        println!(
            "{n} iterations, {} threads (per cloud for voxel/encode/self attention), matching {}",
            rayon_threads(),
            a.pipeline.matching
        );
        println!("{:<16} {:>9} {:>9} {:>9}", "stage", "mean ms", "p50 ms", "min ms");
        for (k, (mean, p50, min)) in rows {
            println!("{k:<16} {mean:>9.2} {p50:>9.2} {min:>9.2}");
        }
        println!("encoder: {:.3} G multiply-adds per cloud, {gflops:.1} GFLOP/s at the p50 time", macs as f64 / 1e9);
        println!("encoder per level (p50 ms; ball query and MLP are thread time summed over workers):");
        println!("{:<6} {:>8} {:>8} {:>11} {:>8}", "level", "wall", "fps", "ball query", "mlp");
        for (k, [f, g, m, w]) in &split {
            if *k == "fp" {
                println!("{k:<6} {w:>8.2}");
            } else {
                println!("{k:<6} {w:>8.2} {f:>8.2} {g:>11.2} {m:>8.2}");
            }
        }
    }
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
