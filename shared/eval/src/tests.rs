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
        assert!(rs.iter().all(|r| r.pair == k && r.te_m.is_finite() && r.overlap > 0.0), "{rs:?}");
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
