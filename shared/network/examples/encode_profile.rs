//! Per-step encoder timings on one KITTI scan: `cargo run --release -p fastreg-network --example
//! encode_profile -- WEIGHTS SCAN.bin [ITERATIONS [TARGET.bin]]`.

use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::{FastReg, Network};
use fastreg_registration::io;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(w), Some(scan)) = (args.get(1), args.get(2)) else {
        return Err("usage: encode_profile WEIGHTS SCAN [ITERATIONS [TARGET]]".into());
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
    println!("{} voxels; median run {:.2} ms, fastest {:.2} ms", xyz.len(), t.total(), runs[0].total());
    for l in 0..4 {
        println!(
            "sa{}: wall {:6.2} = fps {:6.2} + tail; thread time: group {:6.2}  mlp {:6.2}",
            l + 1,
            t.level[l],
            t.fps[l],
            t.group[l],
            t.mlp[l]
        );
    }
    println!("fp : {:6.2}", t.fp);
    // the pair stages: the cloud against itself, or against a second scan when one is given
    let e = fr.encode(&v)?;
    // with a second scan, the pair stages run on the real pair (RANSAC's count depends on it)
    let e2 = match args.get(4) {
        Some(p) => fr.encode(&fr.prepare(&io::read(std::path::Path::new(p))?.0)?)?,
        None => e.clone(),
    };
    let mut pair = Vec::new();
    for _ in 0..=n {
        let t0 = std::time::Instant::now();
        let _ = fr.net.self_attention(&e.keypoints, &e.features);
        let sa = t0.elapsed().as_secs_f64() * 1e3;
        let r = fr.register_encoded(&e, &e2)?;
        pair.push((sa, r.times.attention, r.times.matching, r.times.ransac));
    }
    pair.remove(0);
    let med = |f: fn(&(f64, f64, f64, f64)) -> f64| {
        let mut v: Vec<f64> = pair.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // the parts, inside the pool as the pipeline runs them
    let parts = fastreg_registration::pool::in_pool(|| {
        let mut t = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
        for _ in 0..n {
            let t0 = std::time::Instant::now();
            let _ = fastreg_network::attention::spatial_knn_graph(&e.keypoints);
            let t1 = std::time::Instant::now();
            let knn = fastreg_network::attention::cosine_knn(&e.features, &e2.features);
            let t2 = std::time::Instant::now();
            let _ = fr.net.cross_attention_with(&e.features, &e2.features, knn);
            let t3 = std::time::Instant::now();
            let _ = fastreg_network::matching::argmax_matches(&e.features, &e2.features);
            for (v, (a, b)) in t.iter_mut().zip([(t0, t1), (t1, t2), (t2, t3), (t3, std::time::Instant::now())]) {
                v.push((b - a).as_secs_f64() * 1e3);
            }
        }
        t.map(|mut v| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        })
    });
    println!(
        "in the pool: spatial knn graph {:.2}  cosine knn {:.2}  conv2 {:.2}  argmax {:.2}",
        parts[0], parts[1], parts[2], parts[3]
    );
    println!(
        "self attention {:.2}  cross attention {:.2}  matching {:.2}  ransac {:.2}",
        med(|p| p.0),
        med(|p| p.1),
        med(|p| p.2),
        med(|p| p.3)
    );
    Ok(())
}
