use super::*;
use crate::Point;

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("fastreg-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

fn sample() -> PointCloud {
    PointCloud::new(
        (0..257)
            .map(|i| {
                let f = i as f32;
                Point::new(f * 0.25 - 3.0, (f * 0.37).sin() * 10.0, f * -0.01, (i % 7) as f32 / 7.0)
            })
            .collect(),
    )
}

#[test]
fn round_trip_every_writer() {
    let c = sample();
    let cases = [
        ("a.bin", WriteFormat::KittiBin, Format::KittiBin),
        ("a.pcd", WriteFormat::Pcd(PcdEncoding::Ascii), Format::Pcd(PcdEncoding::Ascii)),
        ("b.pcd", WriteFormat::Pcd(PcdEncoding::Binary), Format::Pcd(PcdEncoding::Binary)),
        ("c.pcd", WriteFormat::Pcd(PcdEncoding::BinaryCompressed), Format::Pcd(PcdEncoding::BinaryCompressed)),
        ("a.ply", WriteFormat::Ply(PlyEncoding::Ascii), Format::Ply(PlyEncoding::Ascii)),
        ("b.ply", WriteFormat::Ply(PlyEncoding::BinaryLittleEndian), Format::Ply(PlyEncoding::BinaryLittleEndian)),
        ("c.ply", WriteFormat::Ply(PlyEncoding::BinaryBigEndian), Format::Ply(PlyEncoding::BinaryBigEndian)),
    ];
    for (name, wf, f) in cases {
        let p = tmp(name);
        write(&p, &c, wf).expect("write");
        let (r, info) = read(&p).expect("read back");
        assert_eq!(info.format, f, "{name}");
        assert_eq!(r, c, "{name}: points differ after a round trip");
        assert!(info.has_intensity);
        assert_eq!(info.dropped_non_finite, 0);
    }
}

#[test]
fn non_finite_points_are_dropped_and_counted() {
    let mut c = sample();
    c.points[3].x = f32::NAN;
    c.points[10].intensity = f32::INFINITY;
    c.points[11].z = f32::NEG_INFINITY;
    for (name, wf) in [
        ("nan.bin", WriteFormat::KittiBin),
        ("nan.pcd", WriteFormat::Pcd(PcdEncoding::Ascii)),
        ("nanb.pcd", WriteFormat::Pcd(PcdEncoding::BinaryCompressed)),
        ("nan.ply", WriteFormat::Ply(PlyEncoding::Ascii)),
    ] {
        let p = tmp(name);
        write(&p, &c, wf).expect("write");
        let (r, info) = read(&p).expect("read");
        assert_eq!(info.points_in_file, 257, "{name}");
        assert_eq!(info.dropped_non_finite, 3, "{name}");
        assert_eq!(r.len(), 254, "{name}");
        assert!(r.points.iter().all(Point::is_finite));
    }
}

fn expect_err(name: &str, bytes: &[u8], needle: &str) {
    let p = tmp(name);
    std::fs::write(&p, bytes).expect("write fixture");
    let e = read(&p).expect_err("malformed file must not read").to_string();
    assert!(e.contains(name), "error `{e}` does not name the file {name}");
    assert!(e.contains(needle), "error `{e}` does not say `{needle}`");
}

#[test]
fn malformed_files_are_named_errors() {
    let c = sample();
    let bin = c.as_bytes().to_vec();
    expect_err("trunc.bin", &bin[..bin.len() - 5], "truncated");
    let pcd_b = pcd::encode(&c, PcdEncoding::Binary);
    expect_err("trunc.pcd", &pcd_b[..pcd_b.len() - 100], "truncated");
    let pcd_a = pcd::encode(&c, PcdEncoding::Ascii);
    expect_err("trunca.pcd", &pcd_a[..pcd_a.len() / 2], "truncated");
    let mut pcd_c = pcd::encode(&c, PcdEncoding::BinaryCompressed);
    let n = pcd_c.len();
    pcd_c.truncate(n - 40);
    expect_err("truncc.pcd", &pcd_c, "truncated");
    let ply_b = ply::encode(&c, PlyEncoding::BinaryLittleEndian);
    expect_err("trunc.ply", &ply_b[..ply_b.len() - 7], "truncated");
    // mislabelled: a PLY file named .pcd, a PCD file named .ply
    expect_err("ply.pcd", &ply_b, "not a PCD file");
    expect_err("pcd.ply", &pcd_b, "not a PLY file");
    expect_err("unknown.xyz", b"1 2 3\n", "unknown point-cloud format");
    let bad_num = String::from_utf8(pcd_a.clone()).expect("ascii").replacen("\n-3 ", "\nabc ", 1);
    expect_err("badnum.pcd", bad_num.as_bytes(), "not a number");
    let no_z = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
    expect_err("noz.ply", no_z, "no `z` field");
    let bad_type = String::from_utf8(pcd_a).expect("ascii").replace("TYPE F F F F", "TYPE F F Q F");
    expect_err("badtype.pcd", bad_type.as_bytes(), "TYPE");
}

#[test]
fn ply_with_faces_and_extra_properties() {
    let text = "ply\nformat ascii 1.0\nelement camera 1\nproperty float k\nelement vertex 2\n\
                property uchar red\nproperty double x\nproperty double y\nproperty double z\n\
                property list uchar int idx\nproperty float reflectance\nelement face 1\n\
                property list uchar int vertex_indices\nend_header\n9\n7 1 2 3 2 5 6 0.5\n8 4 5 6 0 0.25\n3 0 1 1\n";
    let p = tmp("faces.ply");
    std::fs::write(&p, text).expect("write");
    let (c, info) = read(&p).expect("read");
    assert!(info.has_intensity);
    assert_eq!(c.points, vec![Point::new(1.0, 2.0, 3.0, 0.5), Point::new(4.0, 5.0, 6.0, 0.25)]);
}

#[test]
fn pcd_with_mixed_types_and_counts() {
    // x y z as doubles, an rgb U4, a 2-element padding field, intensity as U1
    let mut body = Vec::new();
    for i in 0..3u8 {
        for v in [f64::from(i), 1.5, -2.0] {
            body.extend_from_slice(&v.to_le_bytes());
        }
        body.extend_from_slice(&0xff00ffu32.to_le_bytes());
        body.extend_from_slice(&[0u8; 8]);
        body.push(10 * i);
    }
    let mut f = b"VERSION .7\nFIELDS x y z rgb _ intensity\nSIZE 8 8 8 4 4 1\nTYPE F F F U F U\nCOUNT 1 1 1 1 2 1\n\
                  WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n"
        .to_vec();
    f.extend_from_slice(&body);
    let p = tmp("mixed.pcd");
    std::fs::write(&p, &f).expect("write");
    let (c, _) = read(&p).expect("read");
    assert_eq!(c.points[2], Point::new(2.0, 1.5, -2.0, 20.0));
}

/// Headers that declare more than the file holds are refused before anything is allocated for
/// them, and sizes that overflow are errors, not wrapped counts.
#[test]
fn declared_sizes_are_checked_against_the_bytes_present() {
    let head = |fields: &str, size: &str, ty: &str, count: &str, w: &str, h: &str, data: &str| {
        format!(
            "VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {ty}\nCOUNT {count}\nWIDTH {w}\nHEIGHT {h}\nDATA {data}\n"
        )
    };
    let pad = vec![0u8; 16_000];
    for data in ["binary", "ascii", "binary_compressed"] {
        let mut f = head("x y z", "4 4 4", "F F F", "1 1 1", "4000000000", "1", data).into_bytes();
        f.extend_from_slice(&pad);
        expect_err(&format!("huge-{data}.pcd"), &f, "truncated");
    }
    // a huge COUNT on one field: the record size overflows
    let f = head("x y z", "4 4 4", "F F F", "1 1 4611686018427387904", "1048576", "1", "binary");
    expect_err("count.pcd", f.as_bytes(), "overflow");
    let f = head("x y z", "4 4 4", "F F F", "1 1 1", "4294967296", "4294967296", "binary");
    expect_err("wrap.pcd", f.as_bytes(), "overflow");
    let f = head("x y z", "4 4 4", "F F F", "0 1 1", "1", "1", "ascii") + "1 2\n";
    expect_err("count0.pcd", f.as_bytes(), "COUNT 0");
    let ply = "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
    let mut f = ply.as_bytes().to_vec();
    f.extend_from_slice(&pad);
    expect_err("huge.ply", &f, "truncated");
    let ply = "ply\nformat ascii 1.0\nelement face 4000000000\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    assert!(read(tmp_write("noprops.ply", ply.as_bytes())).is_ok_and(|(c, _)| c.len() == 1));
}

fn tmp_write(name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = tmp(name);
    std::fs::write(&p, bytes).expect("write fixture");
    p
}
