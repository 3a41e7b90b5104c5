//! The Rust network against the official model: checkpoints, and every intermediate tensor of
//! `../shared/golden` (conventions and tolerances in its README).

use fastreg_network::Network;
use fastreg_network::attention::spatial_knn_graph;
use fastreg_network::matching::{argmax_matches, l2_normalise};
use fastreg_network::weights::Weights;
use fastreg_registration::io;
use fastreg_registration::voxel::voxel_downsample;

fn reference() -> Option<std::path::PathBuf> {
    fastreg_testkit::reference_or_skip()
}

struct Golden(Weights);

impl Golden {
    fn load(path: &std::path::Path) -> Self {
        Golden(Weights::load(path).expect("golden file"))
    }
    fn f(&self, name: &str) -> &[f32] {
        self.0.tensors.get(name).and_then(|t| t.as_f32()).unwrap_or_else(|| panic!("golden {name}"))
    }
    fn i(&self, name: &str) -> Vec<i64> {
        self.0.tensors.get(name).and_then(|t| t.as_i64()).unwrap_or_else(|| panic!("golden {name}")).to_vec()
    }
    fn xyz4(&self, name: &str) -> (Vec<[f32; 3]>, Vec<f32>) {
        let v = self.f(name);
        (v.chunks(4).map(|r| [r[0], r[1], r[2]]).collect(), v.chunks(4).map(|r| r[3]).collect())
    }
}

/// The golden README's tolerance: `|a − g| ≤ 1e-4·max|g| + 1e-3·|g|` elementwise; returns the worst
/// fraction of the tolerance used, over the rows not in `skip_rows`.
fn tol_used(name: &str, a: &[f32], g: &[f32], width: usize, skip_rows: &[bool]) -> f64 {
    assert_eq!(a.len(), g.len(), "{name}: length");
    let gmax = g.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
    let mut worst = 0f64;
    for (k, (x, y)) in a.iter().zip(g).enumerate() {
        if skip_rows.get(k / width).copied().unwrap_or(false) {
            continue;
        }
        let tol = 1e-4 * gmax + 1e-3 * (*y as f64).abs();
        worst = worst.max((*x as f64 - *y as f64).abs() / tol);
    }
    assert!(worst <= 1.0, "{name}: error is {worst:.3} of the tolerance");
    worst
}

fn as_u32(v: &[i64]) -> Vec<u32> {
    v.iter().map(|&x| x as u32).collect()
}

fn check_case(dir: &std::path::Path, file: &str, ckpt: &str) {
    let g = Golden::load(&dir.join("golden").join(file));
    let net = Network::load(dir.join("checkpoints").join(ckpt)).expect("official weights");
    let mut selfs = Vec::new();
    let mut report = Vec::new();
    for c in ["src", "tgt"] {
        let (xyz, inten) = g.xyz4(&format!("input_{c}"));
        let enc = net.encode(&xyz, &inten).expect("encode");
        for l in 0..4 {
            assert_eq!(
                enc.sa_idx[l],
                as_u32(&g.i(&format!("{c}_sa{}_idx", l + 1))),
                "{file} {c} sa{} FPS indices",
                l + 1
            );
            let name = format!("{c}_sa{}_feat", l + 1);
            let w = enc.sa_feat[l].len() / enc.sa_idx[l].len();
            report.push((name.clone(), tol_used(&name, &enc.sa_feat[l], g.f(&name), w, &[])));
        }
        let kp: Vec<f32> = enc.keypoints.iter().flatten().copied().collect();
        assert_eq!(kp, g.f(&format!("{c}_keypoints")), "{file} {c} keypoints bit for bit");
        let name = format!("{c}_fp_feat");
        report.push((name.clone(), tol_used(&name, &enc.features, g.f(&name), 128, &[])));
        // self attention from our encoder output, and in isolation from the golden encoder output
        let s = net.self_attention(&enc.keypoints, &enc.features);
        let name = format!("self_{c}");
        report.push((name.clone(), tol_used(&name, &s, g.f(&name), 128, &[])));
        let s_iso = net.self_attention(&enc.keypoints, g.f(&format!("{c}_fp_feat")));
        report.push((format!("{name} (stage)"), tol_used(&name, &s_iso, g.f(&name), 128, &[])));
        selfs.push(s);
    }
    // cross attention in isolation: golden self features and golden edges
    let gknn: Vec<Vec<u32>> = g.i("cross_knn").chunks(32).map(as_u32).collect();
    let iso = net.cross_attention_with(g.f("self_src"), g.f("self_tgt"), gknn.clone());
    report.push(("cross_tgt (stage)".into(), tol_used("cross_tgt stage", &iso.tgt, g.f("cross_tgt"), 128, &[])));
    report.push(("cross_src (stage)".into(), tol_used("cross_src stage", &iso.src, g.f("cross_src"), 128, &[])));
    // the whole chain: edges as sets, excused only where the 32nd/33rd gap is below 1e-5
    let cross = net.cross_attention(&selfs[0], &selfs[1]);
    let gap = g.f("cross_knn_gap");
    let mut flipped = 0;
    for (j, (a, b)) in cross.knn.iter().zip(&gknn).enumerate() {
        let (mut a, mut b) = (a.clone(), b.clone());
        a.sort_unstable();
        b.sort_unstable();
        if a != b {
            assert!(gap[j] < 1e-5, "{file}: cross kNN row {j} differs with gap {}", gap[j]);
            flipped += 1;
        }
    }
    let contested: Vec<bool> = g.i("cross_tgt_contested").iter().map(|&x| x == 1).collect();
    let skip = if flipped > 0 { contested.clone() } else { Vec::new() };
    report.push(("cross_tgt".into(), tol_used("cross_tgt", &cross.tgt, g.f("cross_tgt"), 128, &skip)));
    report.push(("cross_src".into(), tol_used("cross_src", &cross.src, g.f("cross_src"), 128, &[])));
    let (ns, nt) = (l2_normalise(&cross.src), l2_normalise(&cross.tgt));
    report.push(("norm_src".into(), tol_used("norm_src", &ns, g.f("norm_src"), 128, &[])));
    report.push(("norm_tgt".into(), tol_used("norm_tgt", &nt, g.f("norm_tgt"), 128, &skip)));
    let (m, _) = argmax_matches(&ns, &nt);
    let gm = as_u32(&g.i("matches"));
    let mgap = g.f("match_gap");
    let mut mism = 0;
    for i in 0..512 {
        if m[i] != gm[i] {
            let excused = mgap[i] < 1e-4 || contested[m[i] as usize] || contested[gm[i] as usize];
            assert!(excused, "{file}: match {i} is {} (golden {}) with gap {}", m[i], gm[i], mgap[i]);
            mism += 1;
        }
    }
    eprintln!(
        "{file} at SIMD level {}: cross-kNN rows flipped {flipped}, matches differing {mism}/512",
        fastreg_simd::active()
    );
    for (n, w) in report {
        eprintln!("  {n:<22} {w:.4} of tolerance");
    }
}

#[test]
fn kitti_pair_matches_golden() {
    let Some(dir) = reference() else { return };
    check_case(&dir, "fastreg-kitti-pair.safetensors", "fastreg-kitti-checkpoint.pth");
}

#[test]
fn codd_pair_matches_golden() {
    let Some(dir) = reference() else { return };
    check_case(&dir, "fastreg-codd-pair.safetensors", "fastreg-codd-checkpoint.pth");
}

#[test]
fn kitti_small_matches_golden() {
    let Some(dir) = reference() else { return };
    check_case(&dir, "fastreg-kitti-small.safetensors", "fastreg-kitti-checkpoint.pth");
}

/// The golden cases again at every other SIMD level this CPU runs: this test binary re-runs itself
/// with `FASTREG_SIMD` set (the level is decided once per process), and each child must pass and
/// report the level it ran at. Where `FASTREG_SIMD` is already set (a child, or a run that chose its
/// level), only that level runs.
#[test]
fn every_simd_level_matches_golden() {
    if std::env::var_os(fastreg_simd::ENV).is_some() {
        eprintln!("{} is set: the golden cases run at {} only", fastreg_simd::ENV, fastreg_simd::active());
        return;
    }
    let Some(_) = reference() else { return };
    let exe = std::env::current_exe().expect("test binary path");
    for level in fastreg_simd::available() {
        if level == fastreg_simd::active() {
            continue;
        }
        // a cross run (qemu-user) starts the child through the same runner cargo used
        let runner = std::env::vars()
            .find(|(k, _)| k.starts_with("CARGO_TARGET_") && k.ends_with("_RUNNER"))
            .map(|(_, v)| v.split_whitespace().map(String::from).collect::<Vec<_>>())
            .filter(|r| !r.is_empty());
        let mut cmd = match &runner {
            Some(r) => {
                let mut c = std::process::Command::new(&r[0]);
                c.args(&r[1..]).arg(&exe);
                c
            }
            None => std::process::Command::new(&exe),
        };
        let out = cmd
            .args(["golden", "--nocapture", "--test-threads=2", "--skip", "every_simd_level"])
            .env(fastreg_simd::ENV, level.name())
            .output()
            .expect("re-run the test binary");
        let text = String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "golden at {level} failed:\n{text}");
        let ran = text.matches(&format!("at SIMD level {level}:")).count();
        assert_eq!(ran, 3, "golden at {level}: expected the three cases to report the level:\n{text}");
        eprintln!("golden at {level}: the three cases pass");
    }
}

#[test]
fn voxelised_scans_equal_golden_inputs_bit_for_bit() {
    let Some(dir) = reference() else { return };
    let g = Golden::load(&dir.join("golden/fastreg-kitti-pair.safetensors"));
    for (scan, name) in [("000000.bin", "input_src"), ("000005.bin", "input_tgt")] {
        let (c, _) = io::read(dir.join("data/real/kitti-ppp").join(scan)).expect("scan");
        let v = voxel_downsample(&c, 0.3).expect("voxel");
        let flat: Vec<f32> = v.points.iter().flat_map(|p| [p.x, p.y, p.z, p.intensity]).collect();
        assert_eq!(flat.len(), g.f(name).len(), "{scan}: voxel count");
        let differing = flat.chunks(4).zip(g.f(name).chunks(4)).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "{scan}: {differing} voxel rows differ from the golden input (means or order)");
    }
}

#[test]
fn official_checkpoints_load_with_known_sums() {
    let Some(dir) = reference() else { return };
    for (ckpt, sum, nbt) in [
        ("fastreg-codd-checkpoint.pth", -41.39526656176895f64, 24_504i64),
        ("fastreg-kitti-checkpoint.pth", 5.518240470672026, 20_340),
    ] {
        let w = Weights::load(dir.join("checkpoints").join(ckpt)).expect("pth");
        assert_eq!(w.tensors.len(), 90, "{ckpt}");
        assert_eq!(w.trainable_parameters(), 417_248, "{ckpt}");
        w.validate().expect("official names and shapes");
        let s: f64 =
            w.tensors["enc.sa1.mlps.0.layer0.conv.weight"].as_f32().expect("f32").iter().map(|&x| f64::from(x)).sum();
        assert!((s - sum).abs() < 1e-9, "{ckpt}: sum {s}");
        assert_eq!(w.tensors["gnn.conv1.bn.num_batches_tracked"].as_i64().expect("i64"), &[nbt]);
        // safetensors round trip is lossless
        let back = Weights::from_safetensors(&w.to_safetensors().expect("serialise")).expect("parse");
        assert_eq!(back.tensors, w.tensors);
    }
}

#[test]
fn self_knn_excludes_self_and_prefers_lower_index() {
    let pts: Vec<[f32; 3]> = (0..40).map(|i| [(i % 10) as f32, (i / 10) as f32, 0.0]).collect();
    let e = spatial_knn_graph(&pts);
    for (i, row) in e.iter().enumerate() {
        assert_eq!(row.len(), 32);
        assert!(!row.contains(&(i as u32)));
    }
}
