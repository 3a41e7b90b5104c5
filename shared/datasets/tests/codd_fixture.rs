//! The CODD reader on a file written by h5py exactly as CODD's generator writes it
//! (`scripts/make_codd_fixture.py`; gzip 9, h5py automatic chunks, float16 clouds padded to 50 000).

use std::path::Path;

use fastreg_datasets::codd::{CoddFile, get_transform, map_of, pairs};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/m7v3p2s42.hdf5");

#[test]
fn reads_the_h5py_written_snippet() {
    let f = CoddFile::open(Path::new(FIXTURE)).expect("h5py file opens");
    assert_eq!((f.frames, f.vehicles), (2, 3));
    assert_eq!(map_of(Path::new(FIXTURE)), Some(7));
    // printed by the script: per-cloud counts and the f64 sum of x
    let counts = [[1200, 800, 0], [1500, 1000, 300]];
    let sum_x =
        [[-52.63153076171875, 1022.1754150390625, 0.0], [879.1350708007812, 967.6024169921875, 473.43334197998047]];
    for frame in 0..2 {
        let clouds = f.read_frame(frame).expect("frame");
        for v in 0..3 {
            assert_eq!(clouds[v].len(), counts[frame][v], "frame {frame} vehicle {v}: padding stripped");
            let s: f64 = clouds[v].points.iter().map(|p| f64::from(p.x)).sum();
            assert!((s - sum_x[frame][v]).abs() < 1e-6 * (1.0 + s.abs()), "frame {frame} vehicle {v}: {s}");
        }
    }
    assert_eq!(f.lidar_pose(1, 2), [40.0, 1.0, 2.0, -0.5, 90.0, 1.0]);
    // frames 0/25/50/75/100 that exist: only 0; vehicles 0 and 1 are 12.6 m apart, 2 is farther than 30 m
    let ps = pairs(&f).expect("pairs");
    assert_eq!(ps.len(), 1);
    let p = &ps[0];
    assert_eq!((p.frame, p.source, p.target), (0, 0, 1));
    let want =
        get_transform(&f.lidar_pose(0, 1)).expect("pose").inverse() * get_transform(&f.lidar_pose(0, 0)).expect("pose");
    assert!((p.target_from_source.to_homogeneous() - want.to_homogeneous()).abs().max() < 1e-12);
    assert!(f.read_frame(2).is_err());
}
