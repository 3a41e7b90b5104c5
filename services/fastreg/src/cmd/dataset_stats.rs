//! `fastreg dataset-stats`: the distributions of relative distance, rotation and overlap of a
//! CODD-layout folder's pairs, as a table or JSON and a PNG of the three ECDFs.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use fastreg_datasets::codd::{CoddFile, pairs};
use fastreg_registration::metrics::{OVERLAP_GAMMA, overlap_ratio};
use fastreg_registration::voxel::voxel_downsample;
use indicatif::ProgressBar;
use serde_json::json;

use crate::plot::{EcdfPanel, ecdf_png};

fn hdf5_files(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            hdf5_files(&p, out)?;
        } else if p.extension().is_some_and(|x| x == "hdf5" || x == "h5") {
            out.push(p);
        }
    }
    Ok(())
}

fn pct(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() { f64::NAN } else { s[((s.len() - 1) as f64 * q).round() as usize] }
}

pub fn run(dir: &Path, plot: Option<&Path>, as_json: bool) -> Result<()> {
    let mut files = Vec::new();
    hdf5_files(dir, &mut files)?;
    files.sort();
    if files.is_empty() {
        bail!("{}: no .hdf5 snippets", dir.display());
    }
    let (mut dist, mut rot, mut overlap) = (Vec::new(), Vec::new(), Vec::new());
    let bar = ProgressBar::new(files.len() as u64);
    let mut bad = 0;
    for f in &files {
        let file = match CoddFile::open(f) {
            Ok(x) => x,
            Err(e) => {
                bar.println(format!("skipped: {e}"));
                bad += 1;
                continue;
            }
        };
        let ps = pairs(&file)?;
        let mut frame_cache: Option<(usize, Vec<Vec<[f32; 3]>>)> = None;
        for p in ps {
            if frame_cache.as_ref().is_none_or(|c| c.0 != p.frame) {
                let clouds = file.read_frame(p.frame)?;
                let vox =
                    clouds.iter().map(|c| voxel_downsample(c, 0.3).map(|v| v.xyz())).collect::<Result<Vec<_>, _>>()?;
                frame_cache = Some((p.frame, vox));
            }
            let Some((_, vox)) = frame_cache.as_ref() else { continue };
            dist.push(p.target_from_source.translation.vector.norm());
            rot.push(p.target_from_source.rotation.angle().to_degrees());
            overlap.push(overlap_ratio(&vox[p.source], &vox[p.target], &p.target_from_source, OVERLAP_GAMMA));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let share = |v: &[f64], f: &dyn Fn(f64) -> bool| v.iter().filter(|&&x| f(x)).count() as f64 / v.len().max(1) as f64;
    let summary = json!({
        "snippets": files.len() - bad,
        "unreadable": bad,
        "pairs": dist.len(),
        "distance_m": {"p10": pct(&dist, 0.1), "p50": pct(&dist, 0.5), "p90": pct(&dist, 0.9), "max": pct(&dist, 1.0)},
        "rotation_deg": {"p10": pct(&rot, 0.1), "p50": pct(&rot, 0.5), "p90": pct(&rot, 0.9), "max": pct(&rot, 1.0)},
        "overlap": {"min": pct(&overlap, 0.0), "p10": pct(&overlap, 0.1), "p50": pct(&overlap, 0.5), "p90": pct(&overlap, 0.9), "max": pct(&overlap, 1.0),
                    "below_0.2": share(&overlap, &|x| x < 0.2), "below_0.4": share(&overlap, &|x| x < 0.4), "above_0.8": share(&overlap, &|x| x > 0.8)},
    });
    let png = plot.map(Path::to_path_buf).unwrap_or_else(|| dir.join("stats.png"));
    ecdf_png(
        &png,
        &[
            EcdfPanel {
                title: "relative distance",
                xlabel: "m",
                series: vec![("pairs".into(), dist.clone())],
                x_range: Some((0.0, 30.0)),
            },
            EcdfPanel {
                title: "relative rotation",
                xlabel: "degrees",
                series: vec![("pairs".into(), rot.clone())],
                x_range: Some((0.0, 180.0)),
            },
            EcdfPanel {
                title: "overlap ratio",
                xlabel: "fraction of source points",
                series: vec![("pairs".into(), overlap.clone())],
                x_range: Some((0.0, 1.0)),
            },
        ],
        1500,
        450,
    )?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("{} snippets, {} pairs ({} unreadable files)", files.len() - bad, dist.len(), bad);
        for (k, name) in [("distance_m", "distance (m)"), ("rotation_deg", "rotation (°)")] {
            let s = &summary[k];
            println!(
                "{name:<14} p10 {:>7.2}  p50 {:>7.2}  p90 {:>7.2}  max {:>7.2}",
                s["p10"].as_f64().unwrap_or(f64::NAN),
                s["p50"].as_f64().unwrap_or(f64::NAN),
                s["p90"].as_f64().unwrap_or(f64::NAN),
                s["max"].as_f64().unwrap_or(f64::NAN)
            );
        }
        let o = &summary["overlap"];
        println!(
            "overlap        min {:.2}  p10 {:.2}  p50 {:.2}  p90 {:.2}  max {:.2};  < 0.2: {:.0} %  < 0.4: {:.0} %  > 0.8: {:.0} %",
            o["min"].as_f64().unwrap_or(f64::NAN),
            o["p10"].as_f64().unwrap_or(f64::NAN),
            o["p50"].as_f64().unwrap_or(f64::NAN),
            o["p90"].as_f64().unwrap_or(f64::NAN),
            o["max"].as_f64().unwrap_or(f64::NAN),
            100.0 * o["below_0.2"].as_f64().unwrap_or(0.0),
            100.0 * o["below_0.4"].as_f64().unwrap_or(0.0),
            100.0 * o["above_0.8"].as_f64().unwrap_or(0.0),
        );
        println!("plot: {}", png.display());
    }
    Ok(())
}
