//! `fastreg fleet replay` and `fastreg fleet calibrate`: the offline fleet protocol of
//! `fastreg_tracking::replay`, printed.

use anyhow::{Context, Result};
use fastreg_network::{FastReg, Network, pipeline::FastRegConfig};
use fastreg_tracking::confidence::{self, ConfidenceModel};
use fastreg_tracking::replay::{self, BUCKETS, Mode, ReplayConfig, Summary};

use crate::cli::{CalibrateArgs, ReplayArgs, SceneArgs};

fn fastreg(a: &SceneArgs) -> Result<FastReg> {
    let weights = super::weights_path(a.pipeline.weights.as_deref())?;
    let net = Network::load(&weights)
        .and_then(|n| n.with_density(a.pipeline.keypoints))
        .with_context(|| format!("loading {}", weights.display()))?;
    Ok(FastReg::new(net, FastRegConfig { matching: a.pipeline.matching, ..Default::default() }))
}

fn scenes(a: &SceneArgs) -> impl Iterator<Item = Result<(u32, u64, replay::Scene)>> + '_ {
    a.maps.iter().flat_map(move |&m| {
        a.seeds.iter().map(move |&s| {
            replay::scene(m, s, a.agents, a.frames, a.rate_hz, fastreg_registration::voxel::DEFAULT_VOXEL)
                .map(|sc| (m, s, sc))
                .with_context(|| format!("simulating town {m} seed {s}"))
        })
    })
}

pub fn summary_table(name: &str, s: &Summary) -> String {
    let mut o = format!("{name}\n");
    o += &format!(
        "  pair frames {}  registrable (≤ {} m) {}  right pose among registrable {} ({:.3}; registered or tracked {})\n",
        s.pair_frames,
        replay::PAIR_RANGE_M,
        s.registrable,
        s.registrable_right,
        s.recall(),
        s.registrable_reported_right
    );
    o += &format!(
        "  reported (registered + tracked) {}  right {}  precision {:.4}\n",
        s.reported,
        s.reported_right,
        s.precision()
    );
    o += &format!(
        "  status: unknown {}  registered {}  tracked {}  predicted {}\n",
        s.by_status[0], s.by_status[1], s.by_status[2], s.by_status[3]
    );
    o += "  distance    pair frames   reported right   reported wrong\n";
    for ((lo, hi), (r, w, n)) in BUCKETS.iter().zip(&s.by_distance) {
        let b = if hi.is_finite() { format!("{lo:.0}-{hi:.0} m") } else { format!("> {lo:.0} m") };
        o += &format!("  {b:<10} {n:>12} {r:>16} {w:>16}\n");
    }
    o += &format!(
        "  compute: tracked pair {:.1} ms, global pair {:.1} ms ({} globals), per frame {:.1} ms\n",
        s.tracked_ms, s.global_ms, s.globals, s.ms_per_frame
    );
    o
}

pub fn replay(a: &ReplayArgs) -> Result<()> {
    let fr = fastreg(&a.scene)?;
    let model = match &a.confidence {
        Some(p) => ConfidenceModel::from_json(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )?,
        None => fastreg_matcher::shipped_confidence(),
    };
    let mut cfg = ReplayConfig { policy: a.scene.policy, ..Default::default() };
    if a.no_odometry {
        cfg.odometry = None;
    }
    cfg.schedule.idle_retries = !a.no_idle_retries;
    anyhow::ensure!(
        a.gnss_sigma_m.is_finite() && a.gnss_sigma_m >= 0.0,
        "--gnss-sigma-m {}: expected 0 or a positive error (m)",
        a.gnss_sigma_m
    );
    cfg.gnss = (a.gnss_sigma_m > 0.0).then(|| fastreg_datasets::sim::gnss::GnssModel::with_sigma(a.gnss_sigma_m));
    let mut tracked = Vec::new();
    let mut global = Vec::new();
    let mut csv = a.records.as_ref().map(|_| format!("town,seed,{}\n", replay::PairRecord::CSV_HEADER));
    for sc in scenes(&a.scene) {
        let (m, seed, sc) = sc?;
        cfg.mode = Mode::Track;
        cfg.gnss_seed = seed;
        let r = replay::replay(&sc, &fr, &cfg, &model)?;
        if let Some(csv) = &mut csv {
            for x in &r {
                csv.push_str(&format!("{m},{seed},{}\n", x.csv()));
            }
        }
        eprintln!("town {m} seed {seed}: {}", summary_table("tracking", &replay::summarise(&r)));
        tracked.extend(r);
        if a.compare_global {
            cfg.mode = Mode::GlobalEveryFrame;
            let r = replay::replay(&sc, &fr, &cfg, &model)?;
            eprintln!("town {m} seed {seed}: {}", summary_table("global every frame", &replay::summarise(&r)));
            global.extend(r);
        }
    }
    if let (Some(path), Some(csv)) = (&a.records, &csv) {
        std::fs::write(path, csv).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("pair frames, one row each: {}", path.display());
    }
    let st = replay::summarise(&tracked);
    let sg = a.compare_global.then(|| replay::summarise(&global));
    if a.json {
        println!("{}", serde_json::json!({ "tracking": st, "global_every_frame": sg }));
        return Ok(());
    }
    println!("{}", summary_table("tracking (the fleet's schedule)", &st));
    if let Some(sg) = sg {
        println!("{}", summary_table("global registration at every frame", &sg));
    }
    Ok(())
}

pub fn calibrate(a: &CalibrateArgs) -> Result<()> {
    let fr = fastreg(&a.scene)?;
    let cfg = ReplayConfig { policy: a.scene.policy, ..Default::default() };
    let mut samples = Vec::new();
    for sc in scenes(&a.scene) {
        let (m, seed, sc) = sc?;
        let s = replay::calibration_samples(&sc, &fr, &cfg, a.every)?;
        eprintln!("town {m} seed {seed}: {} samples, {} right", s.len(), s.iter().filter(|x| x.1).count());
        samples.extend(s);
    }
    if let Some(p) = &a.samples {
        let lines: String =
            samples.iter().map(|(e, y)| serde_json::json!({ "evidence": e, "right": y }).to_string() + "\n").collect();
        std::fs::write(p, lines).with_context(|| format!("writing {}", p.display()))?;
    }
    let provenance = |(g, gr, t, tr): (usize, usize, usize, usize)| {
        format!(
            "fastreg fleet calibrate --maps {} --seeds {} --agents {} --frames {} --every {} --precision {}: {g} global samples ({gr} right), {t} tracked ({tr} right)",
            a.scene.maps.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(","),
            a.scene.seeds.iter().map(|m| m.to_string()).collect::<Vec<_>>().join(","),
            a.scene.agents,
            a.scene.frames,
            a.every,
            a.precision,
        )
    };
    let mut cal = confidence::calibrate(&samples, a.precision, String::new()).context("calibration")?;
    cal.model.provenance = provenance(cal.counts);
    let (cg, ct, threshold) = (&cal.global_curve, &cal.tracked_curve, cal.model.threshold);
    println!("kind     threshold  published  right  precision  recall");
    for (name, c) in [("global", cg), ("tracked", ct)] {
        for p in c.iter().filter(|p| {
            [0.1, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99].iter().any(|t| (t - p.threshold).abs() < 1e-9)
                || (p.threshold - threshold).abs() < 1e-9
        }) {
            let mark = if (p.threshold - threshold).abs() < 1e-9 { " ← chosen" } else { "" };
            println!(
                "{name:<8} {:>9.2} {:>10} {:>6} {:>10.4} {:>7.4}{mark}",
                p.threshold, p.published, p.right, p.precision, p.recall
            );
        }
    }
    let model = cal.model.clone();
    if let Some(out) = &a.out {
        std::fs::write(out, model.to_json() + "\n").with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    if let Some(p) = &a.plot {
        let series = |c: &[fastreg_tracking::confidence::PrPoint],
                      f: fn(&fastreg_tracking::confidence::PrPoint) -> f64| {
            c.iter().map(|p| (p.threshold, f(p))).collect::<Vec<_>>()
        };
        crate::plot::line_png(
            p,
            &[
                crate::plot::LinePanel {
                    title: "precision by confidence threshold",
                    xlabel: "threshold",
                    ylabel: "precision",
                    series: vec![
                        ("global".into(), series(cg, |p| p.precision)),
                        ("tracked".into(), series(ct, |p| p.precision)),
                    ],
                },
                crate::plot::LinePanel {
                    title: "recall by confidence threshold",
                    xlabel: "threshold",
                    ylabel: "recall",
                    series: vec![
                        ("global".into(), series(cg, |p| p.recall)),
                        ("tracked".into(), series(ct, |p| p.recall)),
                    ],
                },
            ],
            1400,
            520,
        )?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
