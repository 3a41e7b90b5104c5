use std::time::Instant;

use anyhow::{Result, bail};
use fastreg_datasets::codd::{PAIR_FRAMES, write_snippet};
use fastreg_datasets::sim::lidar::SensorMix;
use fastreg_datasets::sim::snippet::{SnippetConfig, sensor_table, sensor_table_text, simulate};
use fastreg_datasets::sim::town::Town;
use fastreg_datasets::sim::{TOWN_HALF, map_style, parse_towns, split_maps};
use fastreg_registration::rng::SplitMix;
use indicatif::{ProgressBar, ProgressStyle};

use crate::cli::SimulateArgs;

/// Default snippets per split: ~43 pairs each gives ≈ 6000 / 1300 / 1300 pairs, the paper's Table I.
fn default_count(split: &str) -> usize {
    if split == "train" { 140 } else { 30 }
}

pub fn run(a: &SimulateArgs) -> Result<()> {
    let mix = a.sensors.as_deref().map(SensorMix::parse).transpose().map_err(|e| anyhow::anyhow!("--sensors: {e}"))?;
    let splits: Vec<&str> = if a.split == "all" { vec!["train", "val", "test"] } else { vec![a.split.as_str()] };
    let mut jobs = Vec::new();
    for split in &splits {
        let Some(mut maps) = split_maps(split) else { bail!("unknown split `{split}`: use train, val, test or all") };
        if let Some(spec) = &a.towns {
            if a.split == "all" {
                bail!("--towns needs a single --split (train, val or test)");
            }
            maps = parse_towns(split, spec).map_err(anyhow::Error::msg)?;
        }
        for k in 0..a.snippets.unwrap_or_else(|| default_count(split)) {
            jobs.push((
                split.to_string(),
                maps[k % maps.len()],
                a.seed
                    .wrapping_mul(100_003)
                    .wrapping_add(k as u64 + 1000 * (*split == "val") as u64 + 2000 * (*split == "test") as u64),
            ));
        }
    }
    let bar = ProgressBar::new((jobs.len() * a.frames) as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames  ETA {eta}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = Instant::now();
    let mut towns: std::collections::HashMap<u32, Town> = std::collections::HashMap::new();
    for (split, map, seed) in jobs {
        let dir = a.out.join(&split);
        std::fs::create_dir_all(&dir)?;
        // counts are drawn here so the file name is known before simulating (and resumable)
        let mut r = SplitMix::new(seed ^ 0xc0dd);
        let v = a.vehicles.unwrap_or_else(|| (0..20).filter(|_| r.unit() < 0.444).count() + 1);
        let p = (0..8).filter(|_| r.unit() < 0.5).count() + 1;
        let path = dir.join(format!("m{map}v{v}p{p}s{seed}.hdf5"));
        if path.exists() && !a.overwrite {
            bar.inc(a.frames as u64);
            continue;
        }
        let town = towns.entry(map).or_insert_with(|| Town::generate(map_style(map), u64::from(map), TOWN_HALF));
        let mut cfg =
            SnippetConfig { frames: a.frames, vehicles: Some(v), pedestrians: Some(p), seed, ..Default::default() };
        if a.only_pair_frames {
            cfg.scan_frames = Some(PAIR_FRAMES.to_vec());
        }
        cfg.lidar.noise_std = a.noise;
        cfg.lidar.dropout = a.dropout;
        cfg.sensors = mix.clone();
        bar.set_message(format!("{split} map {map} ({}) {v} vehicles", map_style(map).name()));
        let snip = simulate(town, &cfg, &|_| bar.inc(1));
        let tmp = path.with_extension("hdf5.part");
        write_snippet(&tmp, &snip)?;
        if cfg.sensors.is_some() {
            let table = path.with_extension("sensors.tsv");
            std::fs::write(&table, sensor_table_text(&sensor_table(&cfg, v)))?;
        }
        std::fs::rename(&tmp, &path)?;
    }
    bar.finish_and_clear();
    println!("done in {:.1} s → {}", t0.elapsed().as_secs_f64(), a.out.display());
    Ok(())
}
