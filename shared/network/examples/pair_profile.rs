//! The whole pair as `FastReg::register` runs it, with its per-stage times:
//! `cargo run --release -p fastreg-network --example pair_profile -- WEIGHTS SRC TGT [ITERATIONS]`.

use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::{FastReg, Network};
use fastreg_registration::io;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(w), Some(s), Some(t)) = (args.get(1), args.get(2), args.get(3)) else {
        return Err("usage: pair_profile WEIGHTS SRC TGT [ITERATIONS]".into());
    };
    let n: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let fr = FastReg::new(Network::load(w)?, FastRegConfig::default());
    let (src, _) = io::read(std::path::Path::new(s))?;
    let (tgt, _) = io::read(std::path::Path::new(t))?;
    let mut runs = Vec::new();
    for _ in 0..=n {
        runs.push(fr.register(&src, &tgt, false)?);
    }
    runs.remove(0);
    runs.sort_by(|a, b| a.wall_ms.total_cmp(&b.wall_ms));
    let r = &runs[runs.len() / 2];
    println!(
        "median wall {:.2} ms (fastest {:.2}); its stages, the two clouds' summed: voxel {:.2} encode {:.2} attention {:.2} match {:.2} ransac {:.2}",
        r.wall_ms, runs[0].wall_ms, r.times.voxel, r.times.encode, r.times.attention, r.times.matching, r.times.ransac
    );
    Ok(())
}
