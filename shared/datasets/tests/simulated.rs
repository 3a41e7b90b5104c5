//! Simulated snippets: written in CODD's layout, read back, paired, and geometrically consistent.

use fastreg_datasets::codd::{CoddFile, get_transform, map_of, pairs, write_snippet};
use fastreg_datasets::sim::bvh::Bvh;
use fastreg_datasets::sim::snippet::{SnippetConfig, simulate};
use fastreg_datasets::sim::town::{Town, TownStyle};
use fastreg_registration::KdIndex;
use fastreg_registration::icp::{IcpConfig, IcpMethod, icp};
use fastreg_registration::metrics::{rotation_error_deg, translation_error};
use fastreg_registration::voxel::voxel_downsample;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("fastreg-sim-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d.join(name)
}

#[test]
fn snippet_round_trip_pairs_and_geometry() {
    let town = Town::generate(TownStyle::Suburb, 11, 160.0);
    let cfg = SnippetConfig { frames: 26, vehicles: Some(4), pedestrians: Some(3), seed: 4, ..Default::default() };
    let snip = simulate(&town, &cfg, &|_| {});
    assert_eq!(snip.clouds.len(), 26);
    assert_eq!(snip.clouds[0].len(), 4);
    for c in &snip.clouds[0] {
        assert!(c.len() > 10_000 && c.len() <= 50_000, "{} points", c.len());
    }
    let path = tmp("m3v4p3s4.hdf5");
    write_snippet(&path, &snip).expect("write");
    assert_eq!(map_of(&path), Some(3));
    let f = CoddFile::open(&path).expect("open");
    assert_eq!((f.frames, f.vehicles), (26, 4));
    let frame0 = f.read_frame(0).expect("frame 0");
    for (a, b) in frame0.iter().zip(&snip.clouds[0]) {
        assert_eq!(a.len(), b.len(), "padding stripped, every point kept");
        for (p, q) in a.points.iter().zip(b) {
            // float16: relative 2^-11
            assert!((p.x - q.x).abs() <= q.x.abs() / 1024.0 + 1e-3 && (p.z - q.z).abs() <= q.z.abs() / 1024.0 + 1e-3);
        }
    }
    // the pair protocol: frames 0 and 25 of 26, c0 < c1 within 30 m
    let ps = pairs(&f).expect("pairs");
    assert!(ps.iter().all(|p| p.source < p.target && p.distance <= 30.0 && (p.frame == 0 || p.frame == 25)));
    assert!(!ps.is_empty(), "spawned within 50 m: some pairs are within 30 m");
    // every stored point lies on the town's surface where its ray from the stored lidar pose hits it
    // (float16 precision), and the pair transform composes as inv(T_c1) · T_c0
    let bvh = Bvh::new(&town.mesh);
    let (mut on_surface, mut total) = (0usize, 0usize);
    for v in 0..f.vehicles {
        let world_from_lidar = get_transform(&f.lidar_pose(0, v)).expect("pose");
        let o = world_from_lidar.translation.vector;
        for q in frame0[v].points.iter().step_by(37) {
            let w = world_from_lidar * nalgebra::Point3::new(q.x as f64, q.y as f64, q.z as f64);
            let d = w.coords - o;
            let range = d.norm();
            total += 1;
            if bvh.cast(&o, &(d / range), 101.0).is_some_and(|h| (h.distance - range).abs() < 0.06 + range / 1024.0) {
                on_surface += 1;
            }
        }
    }
    assert!(on_surface as f64 > 0.9 * total as f64, "{on_surface} of {total} points on the static surface");
    for p in &ps {
        let t0 = get_transform(&f.lidar_pose(p.frame, p.source)).expect("pose");
        let t1 = get_transform(&f.lidar_pose(p.frame, p.target)).expect("pose");
        let x = nalgebra::Point3::new(3.0, -2.0, 0.5);
        assert!((t1 * (p.target_from_source * x) - t0 * x).norm() < 1e-9);
    }
    // ICP started at the truth stays there: the poses and the clouds agree
    for p in ps.iter().take(3) {
        let clouds = f.read_frame(p.frame).expect("frame");
        let s = voxel_downsample(&clouds[p.source], 0.1).expect("voxel").xyz();
        let t = voxel_downsample(&clouds[p.target], 0.1).expect("voxel").xyz();
        let tk = KdIndex::new(&t);
        let cfg = IcpConfig {
            method: IcpMethod::PointToPlane,
            max_correspondence_distance: 0.5,
            max_iterations: 30,
            ..Default::default()
        };
        let r = icp(&s, &tk, &p.target_from_source, &cfg).expect("icp");
        let (te, re) = (
            translation_error(&r.target_from_source, &p.target_from_source),
            rotation_error_deg(&r.target_from_source, &p.target_from_source),
        );
        assert!(te < 0.05, "ICP moved {te} m / {re}° away from the simulator's truth");
    }
}

#[test]
fn deterministic_per_seed() {
    let town = Town::generate(TownStyle::OldTown, 2, 120.0);
    let cfg = SnippetConfig { frames: 2, vehicles: Some(2), pedestrians: Some(1), seed: 9, ..Default::default() };
    let a = simulate(&town, &cfg, &|_| {});
    let b = simulate(&town, &cfg, &|_| {});
    assert_eq!(a.clouds, b.clouds);
    assert_eq!(a.lidar_pose, b.lidar_pose);
    let c = simulate(&town, &SnippetConfig { seed: 10, ..cfg }, &|_| {});
    assert_ne!(a.lidar_pose, c.lidar_pose);
}

#[test]
fn malformed_hdf5_is_a_named_error() {
    let p = tmp("m1v2p1s0.hdf5");
    std::fs::write(&p, b"definitely not hdf5").expect("write");
    let e = CoddFile::open(&p).expect_err("junk");
    assert!(e.to_string().contains("m1v2p1s0.hdf5"), "{e}");
}

#[test]
fn pair_frames_only_gives_the_same_pairs() {
    let town = Town::generate(TownStyle::Campus, 4, 150.0);
    let full = SnippetConfig { frames: 26, vehicles: Some(3), pedestrians: Some(2), seed: 2, ..Default::default() };
    let fast = SnippetConfig { scan_frames: Some(vec![0, 25]), ..full.clone() };
    let a = simulate(&town, &full, &|_| {});
    let b = simulate(&town, &fast, &|_| {});
    assert_eq!(a.lidar_pose, b.lidar_pose);
    assert_eq!(a.clouds[0], b.clouds[0]);
    assert_eq!(a.clouds[25], b.clouds[25]);
    assert!(b.clouds[1].iter().all(Vec::is_empty) && !a.clouds[1][0].is_empty());
}

/// Turn smoothing drives vehicles through junctions: no vehicle turns more than 20° between frames
/// nor jumps sideways (without it, headings snap at road-graph nodes and positions jump with the
/// lane's offset), and straight driving at constant speed is left as it is.
#[test]
fn turn_smoothing_bounds_the_yaw_rate_and_the_acceleration() {
    let town = Town::generate(TownStyle::Suburb, 11, 160.0);
    let base = SnippetConfig {
        frames: 60,
        vehicles: Some(6),
        pedestrians: Some(1),
        seed: 5,
        scan_frames: Some(vec![]),
        ..Default::default()
    };
    let snap = simulate(&town, &base, &|_| {});
    let smooth = simulate(&town, &SnippetConfig { turn_smoothing_s: Some(1.0), ..base }, &|_| {});
    let step = |s: &fastreg_datasets::codd::Snippet| {
        let mut worst = 0f32;
        for f in 1..s.lidar_pose.len() {
            for (a, b) in s.lidar_pose[f].iter().zip(&s.lidar_pose[f - 1]) {
                let d = (a[4] - b[4] + 180.0).rem_euclid(360.0) - 180.0;
                worst = worst.max(d.abs());
            }
        }
        worst
    };
    // vehicle boxes' ground positions (x, y): the second difference between frames is the
    // acceleration times dt² (1 m at 5 Hz is 25 m/s²); within τ of the snippet's ends the window
    // is narrower, so the bound is checked between them
    let xy = |s: &fastreg_datasets::codd::Snippet, f: usize, v: usize| {
        let b = s.vehicle_bbox[f][v];
        [f64::from(b[0]), f64::from(b[1])]
    };
    let second = |s: &fastreg_datasets::codd::Snippet, f: usize, v: usize| {
        let (a, b, c) = (xy(s, f - 1, v), xy(s, f, v), xy(s, f + 1, v));
        (a[0] - 2.0 * b[0] + c[0]).hypot(a[1] - 2.0 * b[1] + c[1])
    };
    let frames = snap.vehicle_bbox.len();
    let vehicles = snap.vehicle_bbox[0].len();
    let worst = |s: &fastreg_datasets::codd::Snippet| {
        (5..frames - 5)
            .flat_map(|f| (0..vehicles).map(move |v| (f, v)))
            .map(|(f, v)| second(s, f, v))
            .fold(0.0, f64::max)
    };
    let (js, jm) = (worst(&snap), worst(&smooth));
    assert!(js > 3.0, "the test needs a jump at a node: worst snapped second difference {js:.2} m");
    assert!(jm < 1.0, "smoothed: worst second difference {jm:.2} m (snapped: {js:.2} m)");
    // where the snapped drive is straight at constant speed over the whole window, it is unchanged
    // (the smoothed drive starts τ = 5 frames later: its frame f is the snapped frame f + 5)
    let mut straight = 0;
    for v in 0..vehicles {
        for f in 5..frames - 5 {
            if (f - 4..=f + 4).all(|g| second(&snap, g, v) < 1e-4) {
                let (a, b) = (xy(&snap, f, v), xy(&smooth, f - 5, v));
                assert!((a[0] - b[0]).hypot(a[1] - b[1]) < 1e-3, "vehicle {v} frame {f}: {a:?} → {b:?}");
                straight += 1;
            }
        }
    }
    assert!(straight > 50, "the test needs straight driving: {straight} frames");
    let (ws, wm) = (step(&snap), step(&smooth));
    assert!(ws > 45.0, "the test needs a junction turn: worst snap {ws}°");
    assert!(wm < 20.0, "smoothed: worst {wm}° per frame (snapped: {ws}°)");
}

/// A drive's digest names its traffic: the same plan gives the same digest, and a drive planned
/// otherwise (turning smoothly, or from another seed) another one, so that a sweep cache keyed by it
/// never serves sweeps cast for a different drive.
#[test]
fn a_drives_digest_names_its_traffic() {
    use fastreg_datasets::sim::snippet::Drive;
    let town = Town::generate(TownStyle::Suburb, 11, 160.0);
    let base = SnippetConfig { frames: 20, vehicles: Some(4), pedestrians: Some(1), seed: 5, ..Default::default() };
    let digest = |cfg: &SnippetConfig| Drive::plan(&town, cfg).digest();
    assert_eq!(digest(&base), digest(&base));
    assert_ne!(digest(&base), digest(&SnippetConfig { turn_smoothing_s: Some(1.0), ..base.clone() }));
    assert_ne!(digest(&base), digest(&SnippetConfig { seed: 6, ..base.clone() }));
}
