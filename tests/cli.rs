//! The `fastreg` command-line tool, run as a process.

mod common;

use common::{reference, run, temp_dir};
use fastreg_registration::io::{self, PcdEncoding, WriteFormat};
use fastreg_registration::{Point, PointCloud};

#[test]
fn info_reads_every_real_file_as_json() {
    let Some(dir) = reference() else { return };
    let mut files = Vec::new();
    for sub in ["data/real/kitti-ppp", "data/real/hdl32"] {
        for e in std::fs::read_dir(dir.join(sub)).expect("folder") {
            let p = e.expect("entry").path();
            if matches!(p.extension().and_then(|x| x.to_str()), Some("bin" | "ply")) {
                files.push(p.to_string_lossy().into_owned());
            }
        }
    }
    files.sort();
    let mut args = vec!["info", "--json"];
    args.extend(files.iter().map(String::as_str));
    let out = run("fastreg", &args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let arr = v.as_array().expect("array");
    assert_eq!(arr.len(), 8);
    for r in arr {
        assert!(r["points"].as_u64().expect("points") > 50_000, "{r}");
        assert!(r["bounds"]["min"].is_array());
    }
}

#[test]
fn info_reports_the_simd_level_and_its_override() {
    let level = |env: Option<&str>| {
        let mut c = std::process::Command::new(common::bin("fastreg"));
        c.args(["info", "--json"]);
        if let Some(v) = env {
            c.env("FASTREG_SIMD", v);
        }
        c.output().expect("spawn")
    };
    let out = level(None);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let available: Vec<&str> =
        v["simd"]["available"].as_array().expect("levels").iter().filter_map(|l| l.as_str()).collect();
    assert_eq!(v["simd"]["active"], v["simd"]["detected"], "{v}");
    assert!(available.contains(&"scalar") && available.contains(&v["simd"]["active"].as_str().expect("active")), "{v}");
    // forced to scalar; a level the CPU lacks is capped to one it has; a typo is refused by name
    let v: serde_json::Value = serde_json::from_slice(&level(Some("scalar")).stdout).expect("json");
    assert_eq!(v["simd"]["active"], "scalar", "{v}");
    let missing = if cfg!(target_arch = "x86_64") { "neon" } else { "avx512" };
    let v: serde_json::Value = serde_json::from_slice(&level(Some(missing)).stdout).expect("json");
    assert_eq!(v["simd"]["capped"], true, "{v}");
    assert!(available.contains(&v["simd"]["active"].as_str().expect("active")), "{v}");
    let out = level(Some("avx9000"));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("FASTREG_SIMD") && err.contains("avx9000"), "{err}");
}

#[test]
fn info_names_a_broken_file_and_fails() {
    let d = temp_dir("cli-info");
    let good = d.join("good.pcd");
    let c = PointCloud::new((0..10).map(|i| Point::new(i as f32, 0.0, f32::NAN.min(1.0), 0.0)).collect());
    io::write(&good, &c, WriteFormat::Pcd(PcdEncoding::Binary)).expect("write");
    let bad = d.join("broken.ply");
    std::fs::write(&bad, b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n").expect("write");
    let out = run("fastreg", &["info", good.to_str().expect("utf8"), bad.to_str().expect("utf8")]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.ply"), "{err}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("points   10"), "{stdout}");
}

#[test]
fn icp_defaults_run_to_convergence_on_a_real_pair_started_3_degrees_off() {
    let Some(dir) = reference() else { return };
    let real = dir.join("data/real/kitti-ppp");
    let gt = real.join("target_from_source_000005_to_000000.txt");
    let gt_pose = fastreg_registration::transform::read(&gt).expect("gt");
    let init =
        fastreg_registration::transform::from_translation_rotvec([0.0; 3], [0.0, 0.0, 3f64.to_radians()]) * gt_pose;
    let init_s = fastreg_registration::transform::format(&init);
    let src = real.join("000005.bin");
    let tgt = real.join("000000.bin");
    let args = |extra: &[&str]| {
        let mut a = vec!["icp", src.to_str().expect("utf8"), tgt.to_str().expect("utf8"), "--init", &init_s, "--json"];
        a.extend_from_slice(extra);
        let out = run("fastreg", &a);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("json")
    };
    let gt_s = gt.to_str().expect("utf8");
    let v = args(&["--gt", gt_s]);
    assert_eq!(v["converged"], true, "{v}");
    assert!(v["iterations"].as_u64().expect("iterations") < 100, "{v}");
    assert!(v["te_m"].as_f64().expect("te") < 0.1 && v["re_deg"].as_f64().expect("re") < 0.5, "{v}");
    // the pipeline's official 10 iterations, and Open3D's cap of 30, stop before it converges
    for cap in ["10", "30"] {
        let v = args(&["--max-iterations", cap, "--gt", gt_s]);
        assert_eq!((v["converged"].as_bool(), v["iterations"].to_string()), (Some(false), cap.to_string()), "{v}");
    }
}

#[test]
fn icp_refines_kitti_pair_from_perturbed_start() {
    let Some(dir) = reference() else { return };
    let real = dir.join("data/real/kitti-ppp");
    let gt = real.join("target_from_source_000005_to_000000.txt");
    let gt_pose = fastreg_registration::transform::read(&gt).expect("gt");
    let init = fastreg_registration::transform::from_translation_rotvec([0.2, 0.1, 0.0], [0.0, 0.0, 0.01]) * gt_pose;
    let init_s = fastreg_registration::transform::format(&init);
    let out = run(
        "fastreg",
        &[
            "icp",
            real.join("000005.bin").to_str().expect("utf8"),
            real.join("000000.bin").to_str().expect("utf8"),
            "--init",
            &init_s,
            "--method",
            "point-to-plane",
            "--max-distance",
            "1.0",
            "--max-iterations",
            "40",
            "--gt",
            gt.to_str().expect("utf8"),
            "--json",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(v["te_m"].as_f64().expect("te") < 0.05, "{v}");
    assert!(v["re_deg"].as_f64().expect("re") < 0.5, "{v}");
    assert_eq!(v["target_from_source"].as_array().expect("rows").len(), 4);
    assert_eq!(v["information"].as_array().expect("6x6").len(), 6);
}

#[test]
fn bad_arguments_are_clear_errors() {
    let out = run("fastreg", &["icp", "/nonexistent/a.bin", "/nonexistent/b.bin"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/a.bin"));
    let out = run("fastreg", &["icp", "a.bin", "b.bin", "--init", "1 2 3"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("12 or 16 numbers"));
    for (flag, v) in [("--voxel", "-1"), ("--voxel", "nan"), ("--max-distance", "0"), ("--max-distance", "inf")] {
        let out = run("fastreg", &["icp", "a.bin", "b.bin", &format!("{flag}={v}")]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(flag), "{flag}={v}: {err}");
    }
}

/// Clouds that cannot determine a transform are errors that say why, never "converged" estimates:
/// one point, one voxel of identical points, coordinates near 1e30.
#[test]
fn degenerate_clouds_are_reported_not_registered() {
    let Some(dir) = reference() else { return };
    let scan = dir.join("data/real/kitti-ppp/000000.bin");
    let d = temp_dir("cli-degenerate");
    let bin = |name: &str, pts: &[[f32; 4]]| {
        let p = d.join(name);
        std::fs::write(&p, pts.iter().flatten().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).expect("write");
        p
    };
    let one = bin("one.bin", &[[1.0, 2.0, 3.0, 0.5]]);
    let same = bin("same.bin", &[[1.0, 2.0, 3.0, 0.5]; 5000]);
    let far: Vec<[f32; 4]> = (0..400).map(|i| [1e30 + (i % 20) as f32 * 1e24, (i / 20) as f32, 0.0, 0.0]).collect();
    let far = bin("far.bin", &far);
    for (cloud, needle) in [(&one, "at least"), (&same, "at least")] {
        let out = run("fastreg", &["register", arg(cloud), arg(&scan)]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(needle), "{}: {err}", cloud.display());
    }
    let out = run("fastreg", &["icp", arg(&far), arg(&far)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("local frame") && err.contains("far.bin"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A path as a command-line argument.
fn arg(p: &std::path::Path) -> &str {
    p.to_str().expect("utf8 path")
}

#[test]
fn convert_register_and_features_with_official_weights() {
    let Some(dir) = reference() else { return };
    let d = temp_dir("cli-register");
    let st = d.join("kitti.safetensors");
    let out = run("fastreg", &["convert", arg(&dir.join("checkpoints/fastreg-kitti-checkpoint.pth")), arg(&st)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("417248 trainable"));
    // a write never replaces its own input, by whatever path it is named
    let before = std::fs::read(&st).expect("converted");
    let same = d.join(".").join("kitti.safetensors");
    let out = run("fastreg", &["convert", arg(&st), arg(&same)]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("also an input"));
    assert_eq!(std::fs::read(&st).expect("still there"), before, "the input is untouched");
    let real = dir.join("data/real/kitti-ppp");
    let gt = real.join("target_from_source_000005_to_000000.txt");
    let out = run(
        "fastreg",
        &[
            "register",
            arg(&real.join("000005.bin")),
            arg(&real.join("000000.bin")),
            "--weights",
            arg(&st),
            "--gt",
            arg(&gt),
            "--icp",
            "--json",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["success"], serde_json::Value::Bool(true), "{v}");
    assert!(v["inliers"].as_u64().expect("inliers") >= 10);
    for stage in ["voxel", "encode", "attention", "match", "ransac", "icp"] {
        assert!(v["ms"][stage].as_f64().expect("stage ms") > 0.0, "{stage}: {v}");
    }
    // bench: per-stage times, and the encoder's per-level split that adds up to its wall time
    let out = run(
        "fastreg",
        &[
            "bench",
            arg(&real.join("000005.bin")),
            arg(&real.join("000000.bin")),
            "--weights",
            arg(&st),
            "--iterations",
            "1",
            "--json",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("bench json");
    for stage in ["encode", "cross_attention", "pair_cached", "pair_total"] {
        assert!(v["stages"][stage]["p50_ms"].as_f64().expect("stage") > 0.0, "{stage}: {v}");
    }
    let lv = &v["encoder_levels"];
    let walls: f64 = ["sa1", "sa2", "sa3", "sa4", "fp"].iter().map(|k| lv[k]["wall_ms"].as_f64().expect("wall")).sum();
    let encode = v["stages"]["encode"]["p50_ms"].as_f64().expect("encode");
    // one iteration, two clouds: the levels' medians sum to within the two clouds' spread
    assert!(walls > 0.3 * encode && walls < 3.0 * encode, "levels {walls} ms, encode {encode} ms: {v}");
    assert!(
        lv["sa1"]["fps_ms"].as_f64().expect("fps") > 0.0 && lv["sa1"]["mlp_thread_ms"].as_f64().expect("mlp") > 0.0
    );
    // features: keypoints and features of one cloud, at the default count and at the paper's
    let (f, cloud0) = (d.join("f.safetensors"), real.join("000000.bin"));
    for (extra, k) in [(&[][..], fastreg_network::DEFAULT_KEYPOINTS), (&["--keypoints", "512"][..], 512)] {
        let mut args = vec!["features", arg(&cloud0), "--weights", arg(&st), "--out", arg(&f)];
        args.extend_from_slice(extra);
        let out = run("fastreg", &args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let bytes = std::fs::read(&f).expect("features file");
        let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).expect("header");
        assert_eq!(header["keypoints"]["shape"], serde_json::json!([k, 3]));
        assert_eq!(header["features"]["shape"], serde_json::json!([k, 128]));
    }
    // a keypoint count the network cannot run is refused, naming it
    let out = run(
        "fastreg",
        &["register", arg(&real.join("000005.bin")), arg(&real.join("000000.bin")), "--keypoints", "100000"],
    );
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("keypoints: 100000"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // a weights file that is not a checkpoint
    let junk = d.join("junk.safetensors");
    std::fs::write(&junk, b"\x02\x00\x00\x00\x00\x00\x00\x00{}").expect("write");
    let out = run(
        "fastreg",
        &["register", arg(&real.join("000005.bin")), arg(&real.join("000000.bin")), "--weights", arg(&junk)],
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Width and height from a PNG's IHDR chunk.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |o: usize| u32::from_be_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    (be(16), be(20))
}

#[test]
fn simulate_then_dataset_stats() {
    let d = temp_dir("cli-sim");
    let sim_args = [
        "simulate",
        "--out",
        d.to_str().expect("utf8"),
        "--split",
        "val",
        "--snippets",
        "1",
        "--frames",
        "26",
        "--vehicles",
        "5",
    ];
    let out = run("fastreg", &sim_args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let files: Vec<_> =
        std::fs::read_dir(d.join("val")).expect("val folder").map(|e| e.expect("entry").path()).collect();
    assert_eq!(files.len(), 1);
    let name = files[0].file_name().and_then(|n| n.to_str()).expect("name").to_string();
    assert!(name.starts_with("m17v5p") && name.ends_with(".hdf5"), "{name}");
    // a second run keeps the existing file (resumable)
    let written = std::fs::metadata(&files[0]).and_then(|m| m.modified()).expect("mtime");
    let again = run("fastreg", &sim_args);
    assert!(again.status.success());
    let kept = std::fs::metadata(&files[0]).and_then(|m| m.modified()).expect("mtime");
    assert_eq!(written, kept, "an existing snippet is kept, not rewritten");
    let png = d.join("stats.png");
    let out =
        run("fastreg", &["dataset-stats", d.to_str().expect("utf8"), "--plot", png.to_str().expect("utf8"), "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["snippets"], 1);
    let pairs = v["pairs"].as_u64().expect("pairs");
    assert!(pairs >= 1, "{v}");
    let o = &v["overlap"];
    assert!(o["min"].as_f64().expect("min") >= 0.0 && o["max"].as_f64().expect("max") <= 1.0);
    assert!(v["distance_m"]["max"].as_f64().expect("max") <= 30.0);
    assert_eq!(png_size(&std::fs::read(&png).expect("png")), (1500, 450));
}

/// Tensors of a safetensors file (metadata ignored: it records when and how the file was made).
fn tensors(path: &std::path::Path) -> std::collections::BTreeMap<String, fastreg_network::weights::Tensor> {
    fastreg_network::Weights::load(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).tensors
}

/// One snippet of 26 frames and 8 vehicles per split in `ds` (train: 15 pairs, 7 batches of 2).
fn tiny_training_set(ds: &str) {
    for split in ["train", "val"] {
        let args = ["simulate", "--out", ds, "--split", split, "--snippets", "1", "--frames", "26", "--vehicles", "8"];
        let out = run("fastreg", &[&args[..], &["--only-pair-frames"]].concat());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
}

/// `fastreg train` on a generated set: logs and curves are written, and a run interrupted after two
/// batches and resumed ends bit-identical to an uninterrupted one.
#[test]
fn train_logs_and_resumes_exactly() {
    let d = temp_dir("cli-train");
    let ds = d.to_str().expect("utf8");
    tiny_training_set(ds);
    let train = |out: &str, extra: &[&str]| {
        let base = ["train", ds, "--out", out, "--batch", "2", "--epochs", "3", "--val-pairs", "2", "--quiet"];
        let o = run("fastreg", &[&base[..], extra].concat());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let (a, b) = (d.join("a"), d.join("b"));
    let (a_s, b_s) = (a.to_str().expect("utf8"), b.to_str().expect("utf8"));
    train(a_s, &["--max-batches", "3", "--val-every", "3"]);
    train(b_s, &["--max-batches", "2"]);
    let log = train(b_s, &["--resume", "--max-batches", "3", "--val-every", "3"]);
    assert!(log.contains("stopped after 3 batches"), "{log}");
    let (ta, tb) = (tensors(&a.join("last.safetensors")), tensors(&b.join("last.safetensors")));
    assert_eq!(ta.len(), tb.len());
    for (name, t) in &ta {
        assert_eq!(Some(t), tb.get(name), "{name} differs after resume");
    }
    // a fresh initialisation would differ: the run did train
    let init = tensors(&a.join("checkpoint.safetensors"));
    assert!(init.contains_key("adam.m") && init.contains_key("adam.v"));
    let batches = std::fs::read_to_string(a.join("batches.csv")).expect("batches.csv");
    assert_eq!(batches.lines().count(), 1 + 3, "{batches}");
    let csv = std::fs::read_to_string(a.join("log.csv")).expect("log.csv");
    let row: Vec<&str> = csv.lines().nth(1).expect("a validation row").split(',').collect();
    assert_eq!(row.len(), 9);
    let recall: f64 = row[6].parse().expect("recall");
    assert!((0.0..=1.0).contains(&recall));
    assert_eq!(png_size(&std::fs::read(a.join("curves.png")).expect("png")), (1400, 500));
    assert!(a.join("best.safetensors").is_file());
    // the trained weights load into the inference network
    fastreg_network::Network::load(a.join("best.safetensors")).expect("inference network from trained weights");

    // `average` of a fresh initialisation and the run's weights (whose config, batch 2, the
    // recalibration uses), BN statistics re-estimated on two batches
    let fresh = d.join("fresh.safetensors");
    fastreg_network::weights::init_official(9).save(&fresh).expect("fresh weights");
    let avg = d.join("avg.safetensors");
    let last = a.join("last.safetensors");
    let args = ["average", arg(&fresh), arg(&last), "--out", arg(&avg), "--recalibrate-bn", ds, "--bn-batches", "2"];
    let o = run("fastreg", &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (tf, tm) = (tensors(&fresh), tensors(&avg));
    let w = fastreg_network::Weights::load(&avg).expect("average");
    assert_eq!(w.metadata.get("fastreg.bn_recalibrated").map(String::as_str), Some("2 batches of 2"));
    let mut stats_moved = 0;
    for (name, t) in &tm {
        let (Some(m), Some(x), Some(y)) =
            (t.as_f32(), ta.get(name).and_then(|t| t.as_f32()), tf.get(name).and_then(|t| t.as_f32()))
        else {
            continue;
        };
        let mean = x.iter().zip(y).map(|(x, y)| (x + y) / 2.0);
        if name.contains("running_") {
            // re-estimated, not the mean of the inputs' statistics
            assert!(m.iter().all(|v| v.is_finite()), "{name}");
            stats_moved += usize::from(m.iter().zip(mean).any(|(v, e)| (v - e).abs() > 1e-4));
        } else {
            assert!(m.iter().zip(mean).all(|(v, e)| (v - e).abs() <= 1e-6 * e.abs().max(1.0)), "{name}");
        }
    }
    assert!(stats_moved > 10, "only {stats_moved} BN statistics were re-estimated");
    fastreg_network::Network::load(&avg).expect("inference network from averaged weights");
    let o = run("fastreg", &["average", arg(&last), arg(&d.join("a/log.csv")), "--out", arg(&avg)]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("log.csv"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Kills the child process when the test ends, whether it passes or panics.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A long run writes `checkpoint.safetensors` and `last.safetensors` at every validation, not only
/// at epoch ends and every few minutes: each logged row's weights can be evaluated while the run goes
/// on. Here an epoch is 7 batches and validation every 2, so the first files must hold batch 2.
#[test]
fn train_checkpoints_at_every_validation() {
    let d = temp_dir("cli-train-val-ckpt");
    let ds = d.to_str().expect("utf8");
    tiny_training_set(ds);
    let out = d.join("run");
    let log = std::fs::File::create(d.join("stderr.txt")).expect("log file");
    let args =
        ["train", ds, "--out", arg(&out), "--batch", "2", "--epochs", "50", "--val-pairs", "2", "--val-every", "2"];
    let child = std::process::Command::new(common::bin("fastreg"))
        .args([&args[..], &["--quiet"]].concat())
        .stderr(log)
        .spawn()
        .expect("spawn fastreg train");
    let mut child = KillOnDrop(child);
    let last = out.join("last.safetensors");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    while !last.is_file() {
        let exited = child.0.try_wait().expect("child status");
        let stderr = std::fs::read_to_string(d.join("stderr.txt")).unwrap_or_default();
        assert!(exited.is_none(), "the run ended before writing last.safetensors: {stderr}");
        assert!(std::time::Instant::now() < deadline, "no last.safetensors after 300 s: {stderr}");
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    // `save` renames a complete file into place, so what is seen is whole
    let w = fastreg_network::Weights::load(&last).expect("last.safetensors");
    assert_eq!(w.metadata.get("fastreg.batches").map(String::as_str), Some("2"), "{:?}", w.metadata);
    let ckpt = fastreg_network::Weights::load(out.join("checkpoint.safetensors")).expect("checkpoint");
    let state: serde_json::Value =
        serde_json::from_str(ckpt.metadata.get("fastreg.state").expect("run state")).expect("state json");
    assert_eq!(state["total"], 2, "{state}");
    assert_eq!(state["log"].as_array().map(Vec::len), Some(1), "one validation row at batch 2: {state}");
    assert!(child.0.try_wait().expect("child status").is_none(), "the run goes on after the checkpoint");
}

/// `fastreg eval` on a generated test split with the shipped weights: the summary table is recomputed
/// here from the per-pair records (buckets, means, recall), and the files and plots are written.
#[test]
fn eval_summary_matches_its_records() {
    let d = temp_dir("cli-eval");
    let ds = d.to_str().expect("utf8");
    let sim = ["simulate", "--out", ds, "--split", "test", "--snippets", "1", "--frames", "26", "--vehicles", "8"];
    let out = run("fastreg", &[&sim[..], &["--only-pair-frames"]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let o = d.join("eval");
    let out = run("fastreg", &["eval", ds, "--json", "--out", o.to_str().expect("utf8"), "--quiet"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let pairs = v["pairs"].as_array().expect("pairs");
    let summary = v["summary"].as_array().expect("summary");
    assert!(!pairs.is_empty());
    let f = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
    for r in pairs {
        let ok = f(r, "te_m") < 0.6 && f(r, "re_deg") < 5.0;
        assert_eq!(r["success"].as_bool(), Some(ok), "{r}");
        assert!((0.0..=1.0).contains(&f(r, "overlap")));
    }
    let methods = ["fastreg", "fastreg+icp", "icp"];
    assert_eq!(summary.len(), methods.len() * 4);
    for s in summary {
        let (m, b) = (s["method"].as_str().expect("method"), f(s, "overlap_above"));
        assert!(methods.contains(&m) && [0.6, 0.5, 0.4, 0.0].contains(&b));
        let rs: Vec<&serde_json::Value> = pairs.iter().filter(|r| r["method"] == m && f(r, "overlap") > b).collect();
        assert_eq!(s["pairs"].as_u64(), Some(rs.len() as u64), "{s}");
        if rs.is_empty() {
            continue;
        }
        let n = rs.len() as f64;
        let mte = rs.iter().map(|r| f(r, "te_m")).sum::<f64>() / n;
        let mre = rs.iter().map(|r| f(r, "re_deg")).sum::<f64>() / n;
        let recall = rs.iter().filter(|r| r["success"] == true).count() as f64 / n;
        let time = rs.iter().map(|r| f(r, "total_ms")).sum::<f64>() / n;
        assert!((f(s, "mte_m") - mte).abs() < 1e-9 && (f(s, "mre_deg") - mre).abs() < 1e-9, "{s}");
        assert!((f(s, "recall") - recall).abs() < 1e-12 && (f(s, "time_ms") - time).abs() < 1e-6, "{s}");
    }
    let csv = std::fs::read_to_string(o.join("pairs.csv")).expect("pairs.csv");
    assert_eq!(csv.lines().count(), 1 + pairs.len());
    assert_eq!(png_size(&std::fs::read(o.join("ecdf.png")).expect("ecdf")), (1500, 450));
    let (w, h) = png_size(&std::fs::read(o.join("pairs.png")).expect("pairs.png"));
    assert!(w == 1000 && h % 500 == 0 && h >= 500, "{w}×{h}");
}

/// `simulate --sensors`: each vehicle's cloud comes from its own lidar, and the assignment is
/// written beside the snippet; a bad list is refused by name.
#[test]
fn simulate_with_a_sensor_mix_writes_each_vehicles_lidar() {
    let d = temp_dir("cli-sensors");
    let ds = d.to_str().expect("utf8");
    let args = ["simulate", "--out", ds, "--split", "test", "--snippets", "1", "--frames", "1", "--vehicles", "3"];
    let out = run("fastreg", &[&args[..], &["--sensors", "vlp16"]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let dir = d.join("test");
    let tsv = std::fs::read_dir(&dir)
        .expect("test folder")
        .map(|e| e.expect("entry").path())
        .find(|p| p.to_string_lossy().ends_with(".sensors.tsv"))
        .expect("the sensor table");
    let text = std::fs::read_to_string(&tsv).expect("table");
    assert_eq!(text.lines().count(), 4, "{text}");
    assert!(text.lines().skip(1).all(|l| l.split('\t').nth(1) == Some("vlp16")), "{text}");
    let snippet = tsv.to_string_lossy().replace(".sensors.tsv", ".hdf5");
    let f = fastreg_datasets::codd::CoddFile::open(std::path::Path::new(&snippet)).expect("snippet");
    let l = fastreg_datasets::sim::lidar::Sensor::Vlp16.model();
    for c in f.read_frame(0).expect("frame 0") {
        assert!(!c.is_empty() && c.len() <= l.rays_per_sweep, "{}", c.len());
        // every return lies on one of the 16 lasers
        for p in c.points.iter().step_by(101) {
            let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
            if r < 2.0 {
                continue;
            }
            let el = f64::from((p.z / r).asin()).to_degrees();
            assert!((0..16).any(|k| (l.elevation_deg(k) - el).abs() < 0.5), "elevation {el}");
        }
    }
    let out = run("fastreg", &[&args[..], &["--sensors", "vlp16:0"]].concat());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sensors"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// `register --thin-source/--thin-target SENSOR:RINGS` with the shipped weights: every real pair
/// registers with either side thinned by laser to 32 and to 16 rings and the other at full density
/// (the KITTI pair's HDL-64E to 32 and 16, the HDL-32E pair to 16); a ring count that does not
/// divide the sensor's is refused.
#[test]
fn register_thins_a_cloud_to_fewer_rings() {
    let Some(r) = reference() else { return };
    let k = r.join("data/real/kitti-ppp");
    let h = r.join("data/real/hdl32");
    let s = |p: std::path::PathBuf| p.to_str().expect("utf8").to_string();
    let kitti =
        (s(k.join("000005.bin")), s(k.join("000000.bin")), s(k.join("target_from_source_000005_to_000000.txt")));
    let hdl = (s(h.join("source.ply")), s(h.join("target.ply")), s(h.join("T_target_source.txt")));
    let cases = [(&kitti, "hdl64e:32"), (&kitti, "hdl64e:16"), (&hdl, "hdl32e:16")];
    for ((src, tgt, gt), thin) in cases {
        for side in ["--thin-source", "--thin-target"] {
            let out = run("fastreg", &["register", src, tgt, "--gt", gt, "--json", side, thin]);
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
            assert_eq!(v["success"], true, "{src} {side} {thin}: {v}");
        }
    }
    let (src, tgt) = (kitti.0.as_str(), kitti.1.as_str());
    let out = run("fastreg", &["register", src, tgt, "--thin-source", "hdl64e:48"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--thin-source hdl64e:48") && err.contains("64 lasers"), "{err}");
}

/// `eval --cross-sensors`: two renderings of one snippet (VLP-16, HDL-32E) give a 2 × 2 matrix as a
/// table, per-pair CSV (4 rows per pair) and a heat map; the incompatible flags and a missing
/// rendering are refused by name.
#[test]
fn eval_cross_sensors_writes_the_matrix() {
    let d = temp_dir("cli-cross");
    let root = d.to_str().expect("utf8");
    for s in ["vlp16", "hdl32e"] {
        let out_dir = d.join(s);
        let args = ["simulate", "--out", out_dir.to_str().expect("utf8"), "--split", "test", "--snippets", "1"];
        let out = run(
            "fastreg",
            &[&args[..], &["--frames", "26", "--vehicles", "4", "--sensors", s, "--only-pair-frames"]].concat(),
        );
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let out_dir = d.join("out");
    let base = ["eval", root, "--cross-sensors", "vlp16,hdl32e", "--max-pairs", "2", "--keypoints", "512", "--quiet"];
    let out = run("fastreg", &[&base[..], &["--out", out_dir.to_str().expect("utf8")]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("recall by source sensor") && table.lines().count() == 4, "{table}");
    let csv = std::fs::read_to_string(out_dir.join("cross_pairs.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 1 + 2 * 4, "{csv}");
    assert!(csv.lines().skip(1).all(|l| l.contains(",vlp16,") || l.contains(",hdl32e,")), "{csv}");
    assert_eq!(png_size(&std::fs::read(out_dir.join("matrix.png")).expect("png")), (1400, 560));
    let out = run("fastreg", &[&base[..], &["--link-f16"]].concat());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--link-f16"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = run("fastreg", &["eval", root, "--cross-sensors", "vlp16,os1-128", "--quiet"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("os1-128"), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::remove_dir_all(&d).ok();
}
