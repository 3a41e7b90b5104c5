//! `fastreg eval`: the paper's evaluation (semantics §6, Table II) on a CODD-layout split, for FastReg,
//! FastReg + ICP, FastReg without attention (given its weights) and ICP from identity.
//!
//! Per pair: TE, RE, success (TE < 0.6 m and RE < 5°), one-sided overlap on the voxelised clouds and
//! the time of every stage, data loading and voxelisation excluded (as the paper times it).

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use fastreg_messages::wire::Precision;
use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::{EncodedCloud, FastReg, Network};
use fastreg_registration::metrics::{
    OVERLAP_GAMMA, is_success, overlap_ratio_indexed, rotation_error_deg, translation_error,
};
use fastreg_registration::{IcpConfig, KdIndex, Pose, icp};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::cli::EvalArgs;
use crate::plot::{EcdfPanel, ScatterPanel, ecdf_png, scatter_png};
use fastreg_datasets::split::{Reader, Split};

/// The overlap buckets of Table II (strict lower bounds).
pub const BUCKETS: [f64; 4] = [0.6, 0.5, 0.4, 0.0];

/// One method's outcome on one pair.
#[derive(Clone, Debug, Serialize)]
pub struct Record {
    pub pair: usize,
    pub file: String,
    pub frame: usize,
    pub source: usize,
    pub target: usize,
    pub distance_m: f64,
    pub overlap: f64,
    pub method: String,
    pub te_m: f64,
    pub re_deg: f64,
    pub success: bool,
    /// Encoder + self attention of both clouds, pair half (cross attention, matching, RANSAC), ICP.
    pub encode_ms: f64,
    pub pair_ms: f64,
    pub icp_ms: f64,
    pub total_ms: f64,
}

/// One row of the summary table.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub method: String,
    pub overlap_above: f64,
    pub pairs: usize,
    pub mte_m: f64,
    pub std_te_m: f64,
    pub mre_deg: f64,
    pub std_re_deg: f64,
    pub recall: f64,
    pub time_ms: f64,
    pub std_time_ms: f64,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt())
}

/// Table II from per-pair records: per method and bucket, mean ± std of TE and RE over every pair
/// (failures included), recall, and time mean ± std.
pub fn summarise(records: &[Record], methods: &[String]) -> Vec<Summary> {
    let mut out = Vec::new();
    for m in methods {
        for &b in &BUCKETS {
            let rs: Vec<&Record> = records.iter().filter(|r| &r.method == m && r.overlap > b).collect();
            let col = |f: fn(&Record) -> f64| -> Vec<f64> { rs.iter().map(|r| f(r)).collect() };
            let (mte, ste) = mean_std(&col(|r| r.te_m));
            let (mre, sre) = mean_std(&col(|r| r.re_deg));
            let (mt, st) = mean_std(&col(|r| r.total_ms));
            let ok = rs.iter().filter(|r| r.success).count();
            out.push(Summary {
                method: m.clone(),
                overlap_above: b,
                pairs: rs.len(),
                mte_m: mte,
                std_te_m: ste,
                mre_deg: mre,
                std_re_deg: sre,
                recall: if rs.is_empty() { f64::NAN } else { ok as f64 / rs.len() as f64 },
                time_ms: mt,
                std_time_ms: st,
            });
        }
    }
    out
}

fn table(rows: &[Summary]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<14} {:>9} {:>6} {:>17} {:>17} {:>7} {:>17}",
        "method", "overlap >", "pairs", "TE m (mean±std)", "RE ° (mean±std)", "recall", "time ms"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{:<14} {:>9.1} {:>6} {:>8.3} ± {:<6.3} {:>8.3} ± {:<6.3} {:>7.3} {:>8.1} ± {:<6.1}",
            r.method,
            r.overlap_above,
            r.pairs,
            r.mte_m,
            r.std_te_m,
            r.mre_deg,
            r.std_re_deg,
            r.recall,
            r.time_ms,
            r.std_time_ms
        );
    }
    s
}

fn csv(records: &[Record]) -> String {
    let mut s = String::from(
        "pair,file,frame,source,target,distance_m,overlap,method,te_m,re_deg,success,encode_ms,pair_ms,icp_ms,total_ms\n",
    );
    for r in records {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{:.3},{:.4},{},{:.5},{:.5},{},{:.3},{:.3},{:.3},{:.3}",
            r.pair,
            r.file,
            r.frame,
            r.source,
            r.target,
            r.distance_m,
            r.overlap,
            r.method,
            r.te_m,
            r.re_deg,
            r.success,
            r.encode_ms,
            r.pair_ms,
            r.icp_ms,
            r.total_ms
        );
    }
    s
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Loads weights into a pipeline with the paper's settings at a density (`--keypoints`).
fn pipeline(path: &Path, density: fastreg_network::Centres, seed: u64) -> Result<FastReg> {
    let net = Network::load(path)
        .and_then(|n| n.with_density(density))
        .with_context(|| format!("weights {}", path.display()))?;
    let mut cfg = FastRegConfig::default();
    cfg.ransac.seed = seed;
    Ok(FastReg::new(net, cfg))
}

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

/// Ego against N remote agents on one frame: with a feature cache every cloud is encoded once and
/// each pair runs only its cross half; without one every pair encodes both of its clouds.
fn throughput(fr: &FastReg, split: &Split, voxel: f64) -> Result<Vec<Throughput>> {
    use fastreg_datasets::codd::CoddFile;
    let mut frame = None;
    for f in &split.files {
        let c = CoddFile::open(f)?;
        if c.vehicles >= 9 {
            frame = Some(c.read_frame(0)?);
            break;
        }
    }
    let Some(clouds) = frame else { bail!("--throughput: no snippet in the split has 9 vehicles") };
    let clouds: Vec<_> = clouds
        .iter()
        .take(9)
        .map(|c| fastreg_registration::voxel::voxel_downsample(c, voxel))
        .collect::<Result<_, _>>()?;
    let _ = fr.encode(&clouds[0])?; // warm-up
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

fn throughput_table(rows: &[Throughput]) -> String {
    let mut s = String::from("agents  cached ms/frame  pairs/s  recomputed ms/frame  pairs/s\n");
    for r in rows {
        let _ = writeln!(
            s,
            "{:>6}  {:>15.1}  {:>7.2}  {:>19.1}  {:>7.2}",
            r.agents, r.cached_ms, r.cached_pairs_per_s, r.recomputed_ms, r.recomputed_pairs_per_s
        );
    }
    s
}

pub fn run(a: &EvalArgs) -> Result<()> {
    let dir = a.data.join(&a.split);
    let split = Split::load(&dir)?;
    let weights = super::weights_path(a.weights.as_deref())?;
    let mut main = pipeline(&weights, a.keypoints, a.seed)?;
    main.cfg.matching = a.matching;
    let no_att = a.weights_no_att.as_deref().map(|p| pipeline(p, a.keypoints, a.seed)).transpose()?;
    let mut methods = vec!["fastreg".to_string(), "fastreg+icp".to_string()];
    if no_att.is_some() {
        methods.push("fastreg-att".into());
    }
    if a.link_f16 {
        methods.push("fastreg-f16link".into());
    }
    let variants: Vec<(String, FastReg)> = a
        .also_matching
        .iter()
        .map(|m| {
            let mut fr = main.clone();
            fr.cfg.matching = *m;
            (format!("fastreg@{m}"), fr)
        })
        .collect();
    methods.extend(variants.iter().map(|(n, _)| n.clone()));
    if !a.no_icp_baseline {
        methods.push("icp".into());
    }
    let n = split.pairs.len();
    let take = if a.max_pairs == 0 { n } else { a.max_pairs.min(n) };
    let chosen: Vec<usize> = (0..take).map(|i| i * n / take).collect();
    let bar = if a.quiet || a.json { ProgressBar::hidden() } else { ProgressBar::new(take as u64) };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} pairs, ETA {eta} | {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let mut reader = Reader::new(&split, main.cfg.voxel);
    let mut records = Vec::new();
    let mut views = Vec::new();
    let icp_cfg = IcpConfig::default();
    // one untimed pair warms caches and the thread pool (the paper drops its first two batches)
    if let Some(&k) = chosen.first() {
        let (s, t, _) = reader.clouds(k)?;
        let _ = main.encode(&s)?;
        let _ = main.encode(&t)?;
    }
    let (mut ok_main, mut done) = (0usize, 0usize);
    for &k in &chosen {
        let (s, t, gt) = reader.clouds(k)?;
        let (fi, p) = &split.pairs[k];
        let file = split.files[*fi].file_name().and_then(|f| f.to_str()).unwrap_or("?").to_string();
        let (sx, tx) = (s.xyz(), t.xyz());
        // one target index per pair: the overlap (untimed) and both ICP methods (each charged its build)
        let t0 = Instant::now();
        let index = KdIndex::new(&tx);
        let index_ms = ms(t0);
        let overlap = overlap_ratio_indexed(&sx, &index, &gt, OVERLAP_GAMMA);
        let rec = |method: &str, est: &Pose, enc: f64, pair: f64, icp_ms: f64| {
            let (te, re) = (translation_error(est, &gt), rotation_error_deg(est, &gt));
            Record {
                pair: k,
                file: file.clone(),
                frame: p.frame,
                source: p.source,
                target: p.target,
                distance_m: p.distance,
                overlap,
                method: method.into(),
                te_m: te,
                re_deg: re,
                success: is_success(te, re),
                encode_ms: enc,
                pair_ms: pair,
                icp_ms,
                total_ms: enc + pair + icp_ms,
            }
        };
        let run_fastreg = |fr: &FastReg| -> Result<(Pose, f64, f64)> {
            let t0 = Instant::now();
            let (es, et) = rayon::join(|| fr.encode(&s), || fr.encode(&t));
            let (es, et) = (es?, et?);
            let enc = ms(t0);
            let t0 = Instant::now();
            let r = fr.register_encoded(&es, &et)?;
            Ok((r.target_from_source, enc, ms(t0)))
        };
        let t0 = Instant::now();
        let (es, et) = rayon::join(|| main.encode(&s), || main.encode(&t));
        let (es, et) = (es?, et?);
        let enc = ms(t0);
        let t0 = Instant::now();
        let est = main.register_encoded(&es, &et)?.target_from_source;
        let pair = ms(t0);
        records.push(rec("fastreg", &est, enc, pair, 0.0));
        if a.link_f16 {
            let flat: Vec<f32> = es.keypoints.iter().flatten().copied().collect();
            let (xyz, features) = fastreg_messages::wire::through_wire(&flat, &es.features, Precision::F16)?;
            let remote = EncodedCloud {
                keypoints: xyz.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                features,
                ..es.clone()
            };
            let t0 = Instant::now();
            let e = main.register_encoded(&remote, &et)?.target_from_source;
            records.push(rec("fastreg-f16link", &e, enc, ms(t0), 0.0));
        }
        for (name, fr) in &variants {
            let t0 = Instant::now();
            let e = fr.register_encoded(&es, &et)?.target_from_source;
            records.push(rec(name, &e, enc, ms(t0), 0.0));
        }
        let t0 = Instant::now();
        let refined = icp(&sx, &index, &est, &icp_cfg)?;
        records.push(rec("fastreg+icp", &refined.target_from_source, enc, pair, index_ms + ms(t0)));
        if let Some(fr) = &no_att {
            let (e, enc, pair) = run_fastreg(fr)?;
            records.push(rec("fastreg-att", &e, enc, pair, 0.0));
        }
        if !a.no_icp_baseline {
            let t0 = Instant::now();
            let r = icp(&sx, &index, &Pose::identity(), &icp_cfg)?;
            records.push(rec("icp", &r.target_from_source, 0.0, 0.0, index_ms + ms(t0)));
        }
        done += 1;
        ok_main += usize::from(records.iter().rev().find(|r| r.method == "fastreg").is_some_and(|r| r.success));
        if views.len() < 4 && a.out.is_some() && views.len() * take / 4 <= done {
            views.push((k, sx, tx, gt, est));
        }
        bar.set_message(format!("FastReg recall so far {:.3}", ok_main as f64 / done as f64));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = summarise(&records, &methods);
    let tp = if a.throughput { throughput(&main, &split, main.cfg.voxel)? } else { Vec::new() };
    if a.json {
        let v = serde_json::json!({ "summary": summary, "pairs": records, "throughput": tp });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", table(&summary));
        if !tp.is_empty() {
            print!("\n{}", throughput_table(&tp));
        }
    }
    if let Some(p) = &a.csv {
        std::fs::write(p, csv(&records)).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out)?;
        std::fs::write(out.join("pairs.csv"), csv(&records))?;
        std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&summary)?)?;
        std::fs::write(out.join("table.txt"), table(&summary))?;
        if !tp.is_empty() {
            std::fs::write(out.join("throughput.txt"), throughput_table(&tp))?;
            std::fs::write(out.join("throughput.json"), serde_json::to_string_pretty(&tp)?)?;
        }
        let series = |f: fn(&Record) -> f64| -> Vec<(String, Vec<f64>)> {
            methods.iter().map(|m| (m.clone(), records.iter().filter(|r| &r.method == m).map(f).collect())).collect()
        };
        ecdf_png(
            &out.join("ecdf.png"),
            &[
                EcdfPanel {
                    title: "translation error",
                    xlabel: "TE (m)",
                    series: series(|r| r.te_m),
                    x_range: Some((0.0, 2.0)),
                },
                EcdfPanel {
                    title: "rotation error",
                    xlabel: "RE (°)",
                    series: series(|r| r.re_deg),
                    x_range: Some((0.0, 10.0)),
                },
                EcdfPanel {
                    title: "time",
                    xlabel: "time per pair (ms)",
                    series: series(|r| r.total_ms),
                    x_range: None,
                },
            ],
            1500,
            450,
        )?;
        let panels: Vec<ScatterPanel> = views
            .iter()
            .flat_map(|(k, sx, tx, gt, est)| {
                let moved =
                    |m: &Pose| -> Vec<[f32; 3]> { fastreg_registration::PointCloud::from_xyz(sx).transformed(m).xyz() };
                let te = translation_error(est, gt);
                [
                    ScatterPanel {
                        title: format!("pair {k}: before"),
                        clouds: vec![("target".into(), tx.clone()), ("source".into(), sx.clone())],
                    },
                    ScatterPanel {
                        title: format!("pair {k}: FastReg (TE {te:.2} m)"),
                        clouds: vec![("target".into(), tx.clone()), ("source".into(), moved(est))],
                    },
                ]
            })
            .collect();
        if !panels.is_empty() {
            scatter_png(&out.join("pairs.png"), &panels, 2, 500)?;
        }
    }
    if records.is_empty() {
        bail!("no pairs evaluated");
    }
    Ok(())
}
