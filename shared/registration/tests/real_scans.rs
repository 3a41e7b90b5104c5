//! Checks on the real scans in the reference folder (`FASTREG_REFERENCE`, set by `.ci/run`).

use fastreg_registration::icp::{IcpConfig, IcpMethod, icp};
use fastreg_registration::metrics::{rotation_error_deg, translation_error};
use fastreg_registration::transform::{self, from_translation_rotvec};
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{KdIndex, Pose, io};

fn reference() -> Option<std::path::PathBuf> {
    fastreg_testkit::reference_or_skip()
}

fn refine(src: &str, tgt: &str, gt: &Pose, voxel: f64) -> Pose {
    let (s, _) = io::read(src).expect("source scan");
    let (t, _) = io::read(tgt).expect("target scan");
    let s = voxel_downsample(&s, voxel).expect("voxel").xyz();
    let t = voxel_downsample(&t, voxel).expect("voxel").xyz();
    // 0.5 m / 3° off the reference, in a direction that is not along the road.
    let init = from_translation_rotvec([0.3, 0.4, 0.0], [0.0, 0.0, 3f64.to_radians()]) * gt;
    assert!(translation_error(&init, gt) > 0.49 && rotation_error_deg(&init, gt) > 2.9);
    let cfg = IcpConfig {
        method: IcpMethod::PointToPlane,
        max_correspondence_distance: 1.0,
        max_iterations: 60,
        ..Default::default()
    };
    let r = icp(&s, &KdIndex::new(&t), &init, &cfg).expect("icp runs");
    r.target_from_source
}

#[test]
fn icp_on_kitti_pair_lands_on_refined_transform() {
    let Some(dir) = reference() else { return };
    let real = dir.join("data/real/kitti-ppp");
    let gt = transform::read(&real.join("target_from_source_000005_to_000000.txt")).expect("gt");
    let est = refine(
        real.join("000005.bin").to_str().expect("utf8"),
        real.join("000000.bin").to_str().expect("utf8"),
        &gt,
        0.1,
    );
    let (te, re) = (translation_error(&est, &gt), rotation_error_deg(&est, &gt));
    eprintln!("kitti 000005→000000: TE {te:.4} m, RE {re:.4}°");
    assert!(te < 0.05 && re < 0.5, "TE {te} RE {re}");
}

#[test]
fn icp_on_hdl32_pair_lands_on_shipped_transform() {
    let Some(dir) = reference() else { return };
    let real = dir.join("data/real/hdl32");
    let gt = transform::read(&real.join("T_target_source.txt")).expect("gt");
    let est = refine(
        real.join("source.ply").to_str().expect("utf8"),
        real.join("target.ply").to_str().expect("utf8"),
        &gt,
        0.1,
    );
    let (te, re) = (translation_error(&est, &gt), rotation_error_deg(&est, &gt));
    eprintln!("hdl32: TE {te:.4} m, RE {re:.4}°");
    assert!(te < 0.10 && re < 1.0, "TE {te} RE {re}");
}

#[test]
fn every_real_file_reads() {
    let Some(dir) = reference() else { return };
    for sub in ["data/real/kitti-ppp", "data/real/hdl32"] {
        for e in std::fs::read_dir(dir.join(sub)).expect("folder") {
            let p = e.expect("entry").path();
            if matches!(p.extension().and_then(|x| x.to_str()), Some("bin" | "ply" | "pcd")) {
                let (c, info) = io::read(&p).expect("reads");
                assert!(c.len() > 50_000, "{}: {} points", p.display(), c.len());
                assert!(info.has_intensity);
            }
        }
    }
}
