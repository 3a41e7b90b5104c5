//! Per-step encoder timings on one KITTI scan: `cargo run --release -p fastreg-network --example
//! encode_profile -- WEIGHTS SCAN.bin [ITERATIONS]`.

use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::{FastReg, Network};
use fastreg_registration::io;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(w), Some(scan)) = (args.get(1), args.get(2)) else {
        return Err("usage: encode_profile WEIGHTS SCAN [ITERATIONS]".into());
    };
    let n: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let fr = FastReg::new(Network::load(w)?, FastRegConfig::default());
    let (cloud, _) = io::read(std::path::Path::new(scan))?;
    let v = fr.prepare(&cloud)?;
    let xyz = v.xyz();
    let inten: Vec<f32> = v.points.iter().map(|p| p.intensity).collect();
    let mut runs = Vec::new();
    for _ in 0..=n {
        runs.push(fr.net.encode(&xyz, &inten)?.times);
    }
    runs.remove(0);
    runs.sort_by(|a, b| a.total().total_cmp(&b.total()));
    let t = runs[runs.len() / 2];
    println!("{} voxels; median run {:.2} ms", xyz.len(), t.total());
    for l in 0..4 {
        println!("sa{}: fps {:6.2}  group {:6.2}  mlp {:6.2}", l + 1, t.fps[l], t.group[l], t.mlp[l]);
    }
    println!("fp : {:6.2}", t.fp);
    Ok(())
}
