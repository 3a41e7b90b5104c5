//! `fastreg bench`: prints the per-stage times `fastreg_eval::timing` measures.

use anyhow::Result;
use serde_json::json;

use super::register::load;
use crate::cli::BenchArgs;

pub fn run(a: &BenchArgs) -> Result<()> {
    let mut fr = load(a.pipeline.weights.as_deref(), a.pipeline.keypoints)?;
    fr.cfg.matching = a.pipeline.matching;
    let src = super::read_cloud(&a.source)?;
    let tgt = super::read_cloud(&a.target)?;
    let b = fastreg_eval::timing::bench_pair(&fr, &src, &tgt, a.iterations)?;
    if a.json {
        let enc: serde_json::Map<String, serde_json::Value> =
            b.levels.iter().map(|(k, l)| (k.to_string(), json!(l))).collect();
        let v: serde_json::Map<String, serde_json::Value> =
            b.stages.iter().map(|(k, s)| (k.to_string(), json!(s))).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(
                &json!({"iterations": b.iterations, "threads": rayon_threads(), "matching": a.pipeline.matching.to_string(), "runtime": super::info::runtime(), "stages": v, "encoder_levels": enc})
            )?
        );
    } else {
        println!("{}", super::info::runtime_line());
        println!(
            "{} iterations, {} threads (per cloud for voxel/encode/self attention), matching {}",
            b.iterations,
            rayon_threads(),
            a.pipeline.matching
        );
        println!("{:<16} {:>9} {:>9} {:>9}", "stage", "mean ms", "p50 ms", "min ms");
        for (k, s) in &b.stages {
            println!("{k:<16} {:>9.2} {:>9.2} {:>9.2}", s.mean_ms, s.p50_ms, s.min_ms);
        }
        println!(
            "encoder: {:.3} G multiply-adds per cloud, {:.1} GFLOP/s at the p50 time",
            b.encoder_macs as f64 / 1e9,
            b.encoder_gflops
        );
        println!("encoder per level (p50 ms; ball query and MLP are thread time summed over workers):");
        println!("{:<6} {:>8} {:>8} {:>11} {:>8}", "level", "wall", "fps", "ball query", "mlp");
        for (k, l) in &b.levels {
            if *k == "fp" {
                println!("{k:<6} {:>8.2}", l.wall_ms);
            } else {
                println!(
                    "{k:<6} {:>8.2} {:>8.2} {:>11.2} {:>8.2}",
                    l.wall_ms, l.fps_ms, l.ball_query_thread_ms, l.mlp_thread_ms
                );
            }
        }
    }
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
