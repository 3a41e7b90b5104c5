//! The pipeline end to end: real pairs with the official weights, and bad input of every kind.

use fastreg_network::pipeline::FastRegConfig;
use fastreg_network::weights::{Tensor, TensorData, Weights, init_official};
use fastreg_network::{Error, FastReg, Network};
use fastreg_registration::metrics::{is_success, rotation_error_deg, translation_error};
use fastreg_registration::{Point, PointCloud, io, transform};

fn reference() -> Option<std::path::PathBuf> {
    fastreg_testkit::reference_or_skip()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("fastreg-net-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d.join(name)
}

/// The real pairs of the reference folder: source, target, ground-truth `target_from_source`.
const REAL_PAIRS: [(&str, &str, &str); 2] = [
    (
        "data/real/kitti-ppp/000005.bin",
        "data/real/kitti-ppp/000000.bin",
        "data/real/kitti-ppp/target_from_source_000005_to_000000.txt",
    ),
    ("data/real/hdl32/source.ply", "data/real/hdl32/target.ply", "data/real/hdl32/T_target_source.txt"),
];

#[test]
fn official_kitti_weights_register_the_real_pairs() {
    let Some(dir) = reference() else { return };
    let fr = FastReg::new(
        Network::load(dir.join("checkpoints/fastreg-kitti-checkpoint.pth")).expect("weights"),
        FastRegConfig::default(),
    );
    for (s, t, g) in REAL_PAIRS {
        let (src, _) = io::read(dir.join(s)).expect("source");
        let (tgt, _) = io::read(dir.join(t)).expect("target");
        let gt = transform::read(&dir.join(g)).expect("gt");
        for icp in [false, true] {
            let r = fr.register(&src, &tgt, icp).expect("registers");
            let (te, re) =
                (translation_error(&r.target_from_source, &gt), rotation_error_deg(&r.target_from_source, &gt));
            eprintln!("{s} icp={icp}: TE {te:.3} m RE {re:.3}° inliers {}", r.ransac.inliers);
            assert!(is_success(te, re), "{s} icp={icp}: TE {te} RE {re}");
            assert_eq!(r.matches.len(), 512);
        }
    }
}

#[test]
fn small_padded_and_bad_clouds() {
    let net = Network::from_weights(&init_official(1)).expect("fresh weights build");
    let fr = FastReg::new(net, FastRegConfig::default());
    // 300 points (fewer than SA1's 6000 centres), with zero padding rows mixed in
    let mut pts: Vec<Point> = (0..300)
        .map(|i| Point::new((i % 20) as f32 * 0.7, (i / 20) as f32 * 0.9, ((i * 7) % 5) as f32 * 0.2, 0.5))
        .collect();
    pts.extend(std::iter::repeat_n(Point::default(), 1000));
    let cloud = PointCloud::new(pts);
    let v = fr.prepare(&cloud).expect("prepare");
    assert_eq!(v.len(), 300, "padding must be stripped before voxelisation");
    let e = fr.encode(&v).expect("small clouds encode");
    assert_eq!(e.keypoints.len(), 512);
    assert_eq!(e.features.len(), 512 * 128);
    assert!(e.features.iter().all(|x| x.is_finite()));
    // one point
    let one = PointCloud::new(vec![Point::new(1.0, 2.0, 3.0, 0.1)]);
    assert_eq!(fr.encode(&one).expect("one point encodes").keypoints.len(), 512);
    // empty: clear error
    let err = fr.encode(&PointCloud::default()).expect_err("empty cloud");
    assert!(err.to_string().contains("empty"), "{err}");
    // NaN straight into the network: clear error naming the point
    let bad = PointCloud::new(vec![Point::new(0.0, 0.0, 0.0, 0.0), Point::new(f32::NAN, 0.0, 0.0, 0.0)]);
    let err = fr.net.encode(&bad.xyz(), &[0.0, 0.0]).expect_err("NaN point");
    assert!(err.to_string().contains("point 1"), "{err}");
    // a pair still goes through (RANSAC reports, does not fail)
    let r = fr.register(&cloud, &cloud, false).expect("pair");
    assert_eq!(r.matches.len(), 512);
}

#[test]
fn weight_errors_name_the_tensor_or_file() {
    let good = init_official(2);
    assert_eq!(good.trainable_parameters(), 417_248);
    let mut missing = good.clone();
    missing.tensors.remove("enc.sa3.mlps.0.layer1.conv.weight");
    let e = Network::from_weights(&missing).expect_err("missing tensor");
    assert!(matches!(&e, Error::Tensor { name, .. } if name == "enc.sa3.mlps.0.layer1.conv.weight"), "{e}");
    let mut shape = good.clone();
    shape.tensors.insert("gnn.conv2.lin_s.weight".into(), Tensor::f32(vec![128, 255], vec![0.0; 128 * 255]));
    let e = Network::from_weights(&shape).expect_err("wrong shape");
    assert!(e.to_string().contains("gnn.conv2.lin_s.weight") && e.to_string().contains("[128, 255]"), "{e}");
    let mut nan = good.clone();
    if let Some(Tensor { data: TensorData::F32(v), .. }) = nan.tensors.get_mut("enc.fp1.mlp.layer0.bn.bn.running_mean")
    {
        v[3] = f32::NAN;
    }
    let e = Network::from_weights(&nan).expect_err("NaN weight");
    assert!(e.to_string().contains("running_mean") && e.to_string().contains("element 3"), "{e}");
    // truncated safetensors and a non-checkpoint .pth
    let p = tmp("w.safetensors");
    good.save(&p).expect("save");
    let bytes = std::fs::read(&p).expect("read");
    let cut = tmp("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 1000]).expect("write");
    let e = Weights::load(&cut).expect_err("truncated");
    assert!(e.to_string().contains("cut.safetensors"), "{e}");
    let pth = tmp("junk.pth");
    std::fs::write(&pth, b"not a zip at all").expect("write");
    let e = Weights::load(&pth).expect_err("junk pth");
    assert!(e.to_string().contains("junk.pth"), "{e}");
    // round trip through a file
    assert_eq!(Weights::load(&p).expect("load").tensors, good.tensors);
}

#[test]
fn truncated_official_checkpoint_is_an_error() {
    let Some(dir) = reference() else { return };
    let bytes = std::fs::read(dir.join("checkpoints/fastreg-kitti-checkpoint.pth")).expect("read");
    let p = tmp("trunc.pth");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).expect("write");
    let e = Weights::load(&p).expect_err("truncated pth");
    assert!(e.to_string().contains("trunc.pth"), "{e}");
}

#[test]
fn encoding_does_not_depend_on_the_thread_schedule() {
    // The SA layers pipeline sampling against grouping + MLP; with one worker the consumer only runs
    // after sampling, with two it races it. Both (and repeated runs) must give identical bits.
    let net = Network::from_weights(&init_official(2)).expect("fresh weights build");
    let mut r = fastreg_registration::rng::SplitMix::new(5);
    let xyz: Vec<[f32; 3]> = (0..9000)
        .map(|_| [r.unit() as f32 * 60.0 - 30.0, r.unit() as f32 * 60.0 - 30.0, r.unit() as f32 * 3.0])
        .collect();
    let inten: Vec<f32> = (0..xyz.len()).map(|_| r.unit() as f32).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| net.encode(&xyz, &inten).expect("encodes"))
    };
    let one = run(1);
    for threads in [2, 3] {
        for _ in 0..3 {
            let e = run(threads);
            assert_eq!(e.sa_idx, one.sa_idx, "{threads} threads");
            assert_eq!(e.sa_feat, one.sa_feat, "{threads} threads");
            assert_eq!(e.features, one.features, "{threads} threads");
            assert_eq!(e.macs, one.macs);
        }
    }
}

#[test]
fn keypoints_per_cloud_are_a_setting_of_the_same_weights() {
    let w = init_official(3);
    let official = Network::from_weights(&w).expect("fresh weights build");
    assert_eq!(official.keypoints(), 512);
    assert_eq!(official.clone().with_keypoints(512).expect("512"), official, "512 is the official network");
    let npoints = |n: &Network| n.sa.iter().map(|l| l.npoint).collect::<Vec<_>>();
    let dense = official.clone().with_keypoints(1024).expect("1024");
    assert_eq!(npoints(&dense), [6000, 2048, 1024, 512]);
    assert_eq!(npoints(&official.clone().with_keypoints(2048).expect("2048")), [6000, 4096, 2048, 1024]);
    for bad in [0, 62, 513, 2050, 4096] {
        let e = official.clone().with_keypoints(bad).expect_err("out of range");
        assert!(matches!(e, Error::Input(_)) && e.to_string().contains(&format!("keypoints: {bad}")), "{e}");
    }
    // explicit centre counts: the keypoint presets are special cases, impossible ones are refused
    for k in [512, 1024, 2048] {
        let preset = official.clone().with_keypoints(k).expect("preset");
        let explicit = official.clone().with_centres([2048usize.max(2 * k), k, k / 2]).expect("explicit");
        assert_eq!(npoints(&explicit), npoints(&preset), "{k}");
    }
    let lean = official.clone().with_centres([2048, 2048, 256]).expect("lean");
    assert_eq!(npoints(&lean), [6000, 2048, 2048, 256]);
    for bad in [[2048, 2048, 2], [1024, 2048, 256], [7000, 2048, 256], [2048, 2049, 256], [2048, 512, 600]] {
        let e = official.clone().with_centres(bad).expect_err("impossible centres");
        let m = e.to_string();
        assert!(matches!(e, Error::Input(_)) && (m.contains("centres") || m.contains("keypoints")), "{bad:?}: {m}");
    }
    use fastreg_network::{Centres, DEFAULT_CENTRES, parse_density};
    assert_eq!(parse_density("2048, 2048,256"), Ok(Centres([2048, 2048, 256])));
    assert_eq!(parse_density("1024"), Ok(Centres([2048, 1024, 512])), "a count is the preset");
    assert_eq!(parse_density(&DEFAULT_CENTRES.to_string()), Ok(DEFAULT_CENTRES), "the default round-trips");
    assert!(parse_density("2048,2048").expect_err("two counts").contains("SA2,SA3,SA4"));
    assert!(parse_density("513").expect_err("odd").contains("keypoints: 513"));
    assert!(parse_density("2048,2048,2").expect_err("SA4 too small").contains("centres"));
    // a 1024-keypoint cloud registers against a 512-keypoint one (fleet agents may differ)
    let mut r = fastreg_registration::rng::SplitMix::new(9);
    let cloud = PointCloud::new(
        (0..9000)
            .map(|_| {
                Point::new(r.unit() as f32 * 60.0 - 30.0, r.unit() as f32 * 60.0 - 30.0, r.unit() as f32 * 3.0, 0.5)
            })
            .collect(),
    );
    let (a, b) = (FastReg::new(dense, FastRegConfig::default()), FastReg::new(official, FastRegConfig::default()));
    let ea = a.encode(&a.prepare(&cloud).expect("prepare")).expect("encode 1024");
    let eb = b.encode(&b.prepare(&cloud).expect("prepare")).expect("encode 512");
    assert_eq!((ea.keypoints.len(), ea.features.len()), (1024, 1024 * 128));
    assert_eq!((eb.keypoints.len(), eb.features.len()), (512, 512 * 128));
    let p = a.register_encoded(&ea, &eb).expect("1024 against 512");
    assert_eq!(p.matches.len(), 1024);
    assert!(p.matches.iter().all(|&j| (j as usize) < 512));
    assert!(p.target_from_source.to_homogeneous().iter().all(|v| v.is_finite()));
}

#[test]
fn pair_matching_parses_and_refuses_by_name() {
    use fastreg_network::pipeline::{DEFAULT_MATCHING, PairMatching};
    assert_eq!(PairMatching::parse("dense"), Ok(PairMatching::Dense));
    assert_eq!(
        PairMatching::parse("c2f:512:5:4"),
        Ok(PairMatching::CoarseToFine { coarse: 512, radius: 5.0, attention: 4.0 })
    );
    assert_eq!(PairMatching::parse(&DEFAULT_MATCHING.to_string()), Ok(DEFAULT_MATCHING), "the default round-trips");
    for bad in ["c2f:512:5", "c2f:511:5:4", "c2f:4096:5:4", "c2f:512:0:4", "c2f:512:5:nan", "sparse", "c2f:512:5:4:1"] {
        let e = PairMatching::parse(bad).expect_err(bad);
        assert!(e.contains(bad), "{bad}: {e}");
    }
}

/// The shipped weights at the default density: coarse to fine and dense both register the real
/// pairs; coarse to fine keeps more inliers than dense matching (its correspondences are gated by
/// position) and marks keypoints with no target near them.
#[test]
fn coarse_to_fine_registers_the_real_pairs() {
    use fastreg_network::pipeline::{NO_MATCH, PairMatching};
    let Some(dir) = reference() else { return };
    let weights = fastreg_testkit::shipped_weights();
    let net =
        Network::load(&weights).expect("weights").with_density(fastreg_network::DEFAULT_CENTRES).expect("density");
    let c2f = FastReg::new(net.clone(), FastRegConfig::default());
    assert!(matches!(c2f.cfg.matching, PairMatching::CoarseToFine { .. }), "coarse to fine is the default");
    let dense = FastReg::new(net, FastRegConfig { matching: PairMatching::Dense, ..Default::default() });
    for (s, t, g) in REAL_PAIRS {
        let (src, _) = io::read(dir.join(s)).expect("source");
        let (tgt, _) = io::read(dir.join(t)).expect("target");
        let gt = transform::read(&dir.join(g)).expect("gt");
        let (es, et) = (
            c2f.encode(&c2f.prepare(&src).expect("prepare")).expect("encode"),
            c2f.encode(&c2f.prepare(&tgt).expect("prepare")).expect("encode"),
        );
        let mut dense_inliers = 0;
        for (name, fr) in [("dense", &dense), ("c2f", &c2f)] {
            let r = fr.register_encoded(&es, &et).expect("registers");
            let (te, re) =
                (translation_error(&r.target_from_source, &gt), rotation_error_deg(&r.target_from_source, &gt));
            eprintln!("{s} {name}: TE {te:.3} m RE {re:.3}° inliers {} fell back {}", r.ransac.inliers, r.fell_back);
            assert!(is_success(te, re), "{s} {name}: TE {te} RE {re}");
            assert_eq!(r.matches.len(), 2048);
            assert!(r.matches.iter().all(|&j| j == NO_MATCH || (j as usize) < 2048));
            if name == "c2f" {
                assert!(!r.fell_back, "{s}: the fine step has support on a real pair");
                assert!(r.ransac.inliers > dense_inliers, "{s}: {} fine inliers", r.ransac.inliers);
            } else {
                assert!(r.matches.iter().all(|&j| j != NO_MATCH), "dense matches every keypoint");
                dense_inliers = r.ransac.inliers;
            }
        }
    }
}
