//! `fastreg eval`: runs the evaluation protocol of `fastreg_eval` over a split, with a progress bar,
//! and prints or writes its records, Table II summary, throughput and plots.

use std::fmt::Write as _;

use anyhow::{Context, Result, bail};
use fastreg_datasets::split::{Reader, Split};
use fastreg_eval::cross::{Cell, CrossRecord, SensorSets, cross_pair, matrix};
use fastreg_eval::{PairId, Protocol, Record, Summary, Throughput, pipeline, spread, summarise, throughput};
use fastreg_registration::Pose;
use fastreg_registration::metrics::translation_error;
use indicatif::{ProgressBar, ProgressStyle};

use crate::cli::EvalArgs;
use crate::plot::{EcdfPanel, HeatPanel, ScatterPanel, ecdf_png, heatmap_png, scatter_png};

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
    let mut s =
        format!("{},overlap,method,te_m,re_deg,success,encode_ms,pair_ms,icp_ms,total_ms\n", PairId::CSV_HEADER);
    for r in records {
        let _ = writeln!(
            s,
            "{},{:.4},{},{:.5},{:.5},{},{:.3},{:.3},{:.3},{:.3}",
            r.id.csv(),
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

/// A bar over `pairs` pairs, hidden for `--quiet` and `--json`.
fn progress(a: &EvalArgs, pairs: usize) -> ProgressBar {
    let bar = if a.quiet || a.json { ProgressBar::hidden() } else { ProgressBar::new(pairs as u64) };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} pairs, ETA {eta} | {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

pub fn run(a: &EvalArgs) -> Result<()> {
    if !a.cross_sensors.is_empty() {
        return run_cross(a);
    }
    let dir = a.data.join(&a.split);
    let split = Split::load(&dir)?;
    let weights = super::weights_path(a.pipeline.weights.as_deref())?;
    let mut main = pipeline(&weights, a.pipeline.keypoints, a.seed)?;
    main.cfg.matching = a.pipeline.matching;
    let mut protocol = Protocol::new(main);
    protocol.no_att = a.weights_no_att.as_deref().map(|p| pipeline(p, a.pipeline.keypoints, a.seed)).transpose()?;
    protocol.link_f16 = a.link_f16;
    protocol.icp_baseline = !a.no_icp_baseline;
    for m in &a.also_matching {
        protocol.also(*m);
    }
    let methods = protocol.methods();
    let chosen = spread(split.pairs.len(), a.max_pairs);
    let take = chosen.len();
    let bar = progress(a, take);
    let mut reader = Reader::new(&split, protocol.main.cfg.voxel);
    let mut records = Vec::new();
    let mut views = Vec::new();
    if let Some(&k) = chosen.first() {
        protocol.warm_up(&mut reader, k)?;
    }
    let (mut ok_main, mut done) = (0usize, 0usize);
    for &k in &chosen {
        let (rs, view) = protocol.pair(&split, &mut reader, k)?;
        done += 1;
        ok_main += usize::from(rs.first().is_some_and(|r| r.success));
        records.extend(rs);
        if views.len() < 4 && a.out.is_some() && views.len() * take / 4 <= done {
            views.push(view);
        }
        bar.set_message(format!("FastReg recall so far {:.3}", ok_main as f64 / done as f64));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = summarise(&records, &methods);
    let tp = if a.throughput { throughput(&protocol.main, &split)? } else { Vec::new() };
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
            methods
                .iter()
                .map(|m| (m.to_string(), records.iter().filter(|r| &r.method == m).map(f).collect()))
                .collect()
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
            .flat_map(|v| {
                let (k, sx, tx, est) = (v.pair, &v.source, &v.target, &v.estimate);
                let moved =
                    |m: &Pose| -> Vec<[f32; 3]> { fastreg_registration::PointCloud::from_xyz(sx).transformed(m).xyz() };
                let te = translation_error(est, &v.target_from_source);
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

fn cross_table(names: &[String], cells: &[Cell]) -> String {
    let mut s = String::from(
        "recall by source sensor (rows) and target sensor (columns): all overlaps (pairs) | scene overlap > 0.4 (pairs)\n",
    );
    let r = |v: f64| if v.is_finite() { format!("{v:.3}") } else { "-".into() };
    let _ = write!(s, "{:<10}", "");
    for n in names {
        let _ = write!(s, " {n:>26}");
    }
    s.push('\n');
    for (i, src) in names.iter().enumerate() {
        let _ = write!(s, "{src:<10}");
        for c in &cells[i * names.len()..(i + 1) * names.len()] {
            let cell = format!("{} ({}) | {} ({})", r(c.recall), c.pairs, r(c.recall_above_04), c.pairs_above_04);
            let _ = write!(s, " {cell:>26}");
        }
        s.push('\n');
    }
    s
}

fn cross_csv(records: &[CrossRecord]) -> String {
    let mut s = format!(
        "{},source_sensor,target_sensor,overlap,cloud_overlap,te_m,re_deg,success,inliers\n",
        PairId::CSV_HEADER
    );
    for r in records {
        let _ = writeln!(
            s,
            "{},{},{},{:.4},{:.4},{:.5},{:.5},{},{}",
            r.id.csv(),
            r.source_sensor,
            r.target_sensor,
            r.overlap,
            r.cloud_overlap,
            r.te_m,
            r.re_deg,
            r.success,
            r.inliers
        );
    }
    s
}

/// `--cross-sensors`: the matrix of [`fastreg_eval::cross`].
fn run_cross(a: &EvalArgs) -> Result<()> {
    let names = &a.cross_sensors;
    for (set, flag) in [
        (a.weights_no_att.is_some(), "--weights-no-att"),
        (a.link_f16, "--link-f16"),
        (!a.also_matching.is_empty(), "--also-matching"),
        (a.throughput, "--throughput"),
    ] {
        if set {
            bail!("{flag} is not part of the cross-sensor matrix (--cross-sensors): run it without");
        }
    }
    let sets = SensorSets::load(&a.data, names, &a.split)?;
    let weights = super::weights_path(a.pipeline.weights.as_deref())?;
    let mut fr = pipeline(&weights, a.pipeline.keypoints, a.seed)?;
    fr.cfg.matching = a.pipeline.matching;
    let chosen = spread(sets.pairs(), a.max_pairs);
    let bar = progress(a, chosen.len());
    let mut readers: Vec<Reader<'_>> = sets.splits.iter().map(|s| Reader::new(s, fr.cfg.voxel)).collect();
    let mut records = Vec::new();
    for &k in &chosen {
        records.extend(cross_pair(&fr, &sets, &mut readers, k)?);
        let ok = records.iter().filter(|r| r.success).count();
        bar.set_message(format!("recall so far {:.3}", ok as f64 / records.len().max(1) as f64));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let cells = matrix(names, &records);
    let text = cross_table(names, &cells);
    if a.json {
        let v = serde_json::json!({ "matrix": cells, "pairs": records });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{text}");
    }
    if let Some(p) = &a.csv {
        std::fs::write(p, cross_csv(&records)).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        std::fs::write(out.join("cross_pairs.csv"), cross_csv(&records))?;
        std::fs::write(out.join("matrix.json"), serde_json::to_string_pretty(&cells)?)?;
        std::fs::write(out.join("matrix.txt"), &text)?;
        let grid = |f: fn(&Cell) -> f64| -> Vec<Vec<f64>> {
            cells.chunks(names.len()).map(|row| row.iter().map(f).collect()).collect()
        };
        let (all, above) = (grid(|c| c.recall), grid(|c| c.recall_above_04));
        let panel = |title, values| HeatPanel {
            title,
            rows: names,
            columns: names,
            row_label: "source sensor",
            column_label: "target sensor",
            values,
        };
        heatmap_png(
            &out.join("matrix.png"),
            &[panel("recall, all overlaps", all), panel("recall, scene overlap > 0.4", above)],
            0.8,
            1400,
            560,
        )?;
    }
    Ok(())
}
