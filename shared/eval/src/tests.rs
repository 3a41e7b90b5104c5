use std::path::PathBuf;

use fastreg_datasets::codd::write_snippet;
use fastreg_datasets::sim::snippet::{SnippetConfig, simulate};
use fastreg_datasets::sim::town::{Town, TownStyle};
use fastreg_network::pipeline::PairMatching;
use fastreg_registration::metrics::translation_error;

use super::*;

fn shipped() -> PathBuf {
    fastreg_testkit::shipped_weights()
}

#[test]
fn method_names_are_the_record_column_and_pad_in_tables() {
    let m = PairMatching::Dense;
    let names: Vec<String> = [
        Method::FastReg,
        Method::FastRegIcp,
        Method::FastRegNoAtt,
        Method::FastRegF16Link,
        Method::FastRegAt(m),
        Method::Icp,
    ]
    .iter()
    .map(|m| m.to_string())
    .collect();
    assert_eq!(names, ["fastreg", "fastreg+icp", "fastreg-att", "fastreg-f16link", "fastreg@dense", "icp"]);
    assert_eq!(format!("[{:<9}]", Method::Icp), "[icp      ]");
    assert_eq!(spread(10, 4), [0, 2, 5, 7]);
    assert_eq!(spread(3, 0), [0, 1, 2]);
    assert_eq!(spread(3, 9), [0, 1, 2]);
}

/// Every method gives one record per pair, in `methods()` order; the f16 link and the other
/// matching are scored on the main pipeline's encodings, and the summary counts what it was given.
#[test]
fn every_method_scores_every_pair_of_a_simulated_split() {
    let dir = std::env::temp_dir().join(format!("fastreg-eval-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let town = Town::generate(TownStyle::Suburb, 5, 150.0);
    let cfg = SnippetConfig { frames: 1, vehicles: Some(3), pedestrians: Some(1), seed: 3, ..Default::default() };
    write_snippet(&dir.join("m1v3p1s3.hdf5"), &simulate(&town, &cfg, &|_| {})).expect("snippet");
    let split = Split::load(&dir).expect("split");
    let main = pipeline(&shipped(), "512".parse().expect("density"), 0).expect("shipped weights");
    let mut protocol = Protocol::new(main);
    protocol.link_f16 = true;
    protocol.also(PairMatching::Dense);
    let methods = protocol.methods();
    assert_eq!(methods.len(), 5, "{methods:?}");
    let mut reader = Reader::new(&split, protocol.main.cfg.voxel);
    let mut records = Vec::new();
    for k in spread(split.pairs.len(), 2) {
        let (rs, view) = protocol.pair(&split, &mut reader, k).expect("pair");
        let order: Vec<Method> = rs.iter().map(|r| r.method).collect();
        assert_eq!(order.len(), methods.len());
        assert!(methods.iter().all(|m| order.contains(m)), "{order:?}");
        assert!(rs.iter().all(|r| r.id.pair == k && r.te_m.is_finite() && r.overlap > 0.0), "{rs:?}");
        assert_eq!(translation_error(&view.estimate, &view.target_from_source), rs[0].te_m);
        assert_eq!(rs[0].encode_ms, rs[1].encode_ms, "the f16 link reuses the main encodings");
        records.extend(rs);
    }
    std::fs::remove_dir_all(&dir).expect("remove");
    let summary = summarise(&records, &methods);
    assert_eq!(summary.len(), methods.len() * BUCKETS.len());
    let all = summary.iter().find(|s| s.method == Method::FastReg && s.overlap_above == 0.0).expect("row");
    assert_eq!(all.pairs, records.len() / methods.len());
    assert!(protocol.pair(&split, &mut reader, split.pairs.len()).is_err(), "out of range");
}

/// The cross-sensor matrix on one scene rendered with a VLP-16 and with an HDL-32E: the renderings
/// share their pairs and truth, every pair gives one record per (source, target) sensor with the
/// clouds' own overlap and the scene's (one per pair), the cells count them; a rendering of another
/// scene is refused by name.
#[test]
fn the_cross_sensor_matrix_registers_every_sensor_combination() {
    use crate::cross::{SensorSets, cross_pair, matrix};
    use fastreg_datasets::sim::lidar::SensorMix;
    let dir = std::env::temp_dir().join(format!("fastreg-eval-cross-{}", std::process::id()));
    let town = Town::generate(TownStyle::Suburb, 5, 150.0);
    let names: Vec<String> = ["vlp16", "hdl32e"].map(String::from).to_vec();
    for (n, seed) in [("vlp16", 3), ("hdl32e", 3), ("other", 4)] {
        let sensors = Some(SensorMix::parse(if n == "other" { "vlp16" } else { n }).expect("sensor"));
        let cfg =
            SnippetConfig { frames: 1, vehicles: Some(3), pedestrians: Some(0), seed, sensors, ..Default::default() };
        let d = dir.join(n).join("test");
        std::fs::create_dir_all(&d).expect("temp dir");
        write_snippet(&d.join("m1v3p0s3.hdf5"), &simulate(&town, &cfg, &|_| {})).expect("snippet");
    }
    let sets = SensorSets::load(&dir, &names, "test").expect("renderings of one scene");
    let fr = pipeline(&shipped(), "512".parse().expect("density"), 0).expect("shipped weights");
    let mut readers: Vec<Reader<'_>> = sets.splits.iter().map(|s| Reader::new(s, fr.cfg.voxel)).collect();
    let mut records = Vec::new();
    for k in spread(sets.pairs(), 2) {
        let rs = cross_pair(&fr, &sets, &mut readers, k).expect("pair");
        assert_eq!(rs.len(), 4);
        let combos: Vec<(&str, &str)> =
            rs.iter().map(|r| (r.source_sensor.as_str(), r.target_sensor.as_str())).collect();
        for c in [("vlp16", "vlp16"), ("vlp16", "hdl32e"), ("hdl32e", "vlp16"), ("hdl32e", "hdl32e")] {
            assert!(combos.contains(&c), "{combos:?}");
        }
        assert!(
            rs.iter().all(|r| r.id.pair == k && (0.0..=1.0).contains(&r.cloud_overlap) && r.te_m.is_finite()),
            "{rs:?}"
        );
        assert!(rs.iter().all(|r| r.overlap == rs[0].overlap), "one scene overlap per pair: {rs:?}");
        records.extend(rs);
    }
    let cells = matrix(&names, &records);
    assert_eq!(cells.len(), 4);
    assert!(cells.iter().all(|c| c.pairs == records.len() / 4), "{cells:?}");
    let odd = ["vlp16", "other"].map(String::from).to_vec();
    let err = SensorSets::load(&dir, &odd, "test").expect_err("another scene").to_string();
    assert!(err.contains("other") && (err.contains("differs") || err.contains("pairs")), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
