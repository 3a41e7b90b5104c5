//! PCD v0.7 (Point Cloud Library): header, then `ascii`, `binary` (interleaved records) or
//! `binary_compressed` (LZF over the fields laid out one after another).

use std::path::Path;

use super::{FieldMap, Format, ReadInfo, Scalar, lzf};
use crate::{Error, Point, PointCloud, Result};

/// The PCD `DATA` encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PcdEncoding {
    Ascii,
    Binary,
    BinaryCompressed,
}

impl std::fmt::Display for PcdEncoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PcdEncoding::Ascii => "ascii",
            PcdEncoding::Binary => "binary",
            PcdEncoding::BinaryCompressed => "binary_compressed",
        })
    }
}

struct Field {
    name: String,
    scalar: Scalar,
    count: usize,
    /// Byte offset of the field in an interleaved record.
    offset: usize,
}

fn scalar(ty: &str, size: usize) -> Option<Scalar> {
    Some(match (ty, size) {
        ("F", 4) => Scalar::F32,
        ("F", 8) => Scalar::F64,
        ("I", 1) => Scalar::I8,
        ("I", 2) => Scalar::I16,
        ("I", 4) => Scalar::I32,
        ("I", 8) => Scalar::I64,
        ("U", 1) => Scalar::U8,
        ("U", 2) => Scalar::U16,
        ("U", 4) => Scalar::U32,
        ("U", 8) => Scalar::U64,
        _ => return None,
    })
}

pub(super) fn parse(path: &Path, bytes: &[u8]) -> Result<(PointCloud, ReadInfo)> {
    let bad = |what: String| Error::format(path, what);
    let mut pos = 0;
    let (mut names, mut sizes, mut types, mut counts) = (None, None, None, None::<Vec<usize>>);
    let (mut width, mut height, mut points) = (None::<usize>, 1usize, None::<usize>);
    let encoding;
    loop {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e)
            .ok_or_else(|| bad("not a PCD file, or truncated header: no DATA line".into()))?;
        let line =
            std::str::from_utf8(&bytes[pos..end]).map_err(|_| bad("not a PCD file: header is not text".into()))?.trim();
        pos = end + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or_default().to_ascii_uppercase();
        let rest: Vec<&str> = it.collect();
        let nums = |what: &str| -> Result<Vec<usize>> {
            rest.iter().map(|s| s.parse().map_err(|_| bad(format!("PCD header: bad {what} value `{s}`")))).collect()
        };
        let one = |what: &str| -> Result<usize> {
            match nums(what)?.as_slice() {
                [v] => Ok(*v),
                _ => Err(bad(format!("PCD header: {what} needs one number"))),
            }
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => names = Some(rest.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
            "SIZE" => sizes = Some(nums("SIZE")?),
            "TYPE" => types = Some(rest.iter().map(|s| s.to_ascii_uppercase()).collect::<Vec<_>>()),
            "COUNT" => counts = Some(nums("COUNT")?),
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = one("HEIGHT")?,
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                encoding = match rest.first().map(|s| s.to_ascii_lowercase()).as_deref() {
                    Some("ascii") => PcdEncoding::Ascii,
                    Some("binary") => PcdEncoding::Binary,
                    Some("binary_compressed") => PcdEncoding::BinaryCompressed,
                    other => {
                        return Err(bad(format!("PCD header: unknown DATA encoding {other:?}")));
                    }
                };
                break;
            }
            _ if names.is_none() => {
                return Err(bad(format!("not a PCD file: unexpected header line `{line}`")));
            }
            _ => return Err(bad(format!("PCD header: unknown line `{line}`"))),
        }
    }
    let names = names.ok_or_else(|| bad("PCD header: no FIELDS line".into()))?;
    let sizes = sizes.ok_or_else(|| bad("PCD header: no SIZE line".into()))?;
    let types = types.ok_or_else(|| bad("PCD header: no TYPE line".into()))?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(bad(format!(
            "PCD header: FIELDS has {} entries but SIZE {}, TYPE {}, COUNT {}",
            names.len(),
            sizes.len(),
            types.len(),
            counts.len()
        )));
    }
    let mut fields = Vec::with_capacity(names.len());
    // every size below is checked against overflow, and the data's length bounds every allocation
    let too_big = || bad("PCD header: the sizes it declares overflow".into());
    let mut rec = 0usize;
    for (k, name) in names.iter().enumerate() {
        let s = scalar(&types[k], sizes[k])
            .ok_or_else(|| bad(format!("PCD header: field `{name}` has TYPE {} SIZE {}", types[k], sizes[k])))?;
        if counts[k] == 0 {
            return Err(bad(format!("PCD header: field `{name}` has COUNT 0")));
        }
        fields.push(Field { name: name.clone(), scalar: s, count: counts[k], offset: rec });
        rec = s.size().checked_mul(counts[k]).and_then(|b| rec.checked_add(b)).ok_or_else(too_big)?;
    }
    let width = width.ok_or_else(|| bad("PCD header: no WIDTH line".into()))?;
    let cells = width.checked_mul(height).ok_or_else(too_big)?;
    let n = points.unwrap_or(cells);
    if n != cells {
        return Err(bad(format!("PCD header: POINTS {n} ≠ WIDTH {width} × HEIGHT {height}")));
    }
    let map = FieldMap::find(path, &names)?;
    let data = &bytes[pos..];
    let data_bytes = n.checked_mul(rec).ok_or_else(too_big)?;
    // an ascii point takes at least two bytes per value (a digit and a separator)
    let least = match encoding {
        PcdEncoding::Ascii => n.saturating_mul(2),
        PcdEncoding::Binary => data_bytes,
        // LZF expands at most 264 bytes per 3-byte back reference
        PcdEncoding::BinaryCompressed => data_bytes.div_ceil(88),
    };
    if data.len() < least {
        return Err(bad(format!(
            "truncated: the header declares {n} points of {rec} bytes, the file holds {} bytes of {encoding} data",
            data.len()
        )));
    }
    let mut out = Vec::with_capacity(n);
    // `value(k)` decodes the first element of field k for the current point.
    let point_from = |value: &dyn Fn(usize) -> f64| {
        let v = |k: usize| value(k) as f32;
        Point::new(v(map.xyz[0]), v(map.xyz[1]), v(map.xyz[2]), map.intensity.map(v).unwrap_or(0.0))
    };
    match encoding {
        PcdEncoding::Ascii => {
            let text = std::str::from_utf8(data).map_err(|_| bad("PCD ascii data is not text".into()))?;
            let mut col_of = Vec::with_capacity(fields.len());
            let mut c = 0;
            for f in &fields {
                col_of.push(c);
                c += f.count;
            }
            let cols = c;
            let mut lines = text.lines().filter(|l| !l.trim().is_empty());
            for i in 0..n {
                let line =
                    lines.next().ok_or_else(|| bad(format!("truncated: PCD ascii data has {i} of {n} points")))?;
                let toks: Vec<&str> = line.split_whitespace().collect();
                if toks.len() != cols {
                    let cut = if lines.clone().next().is_none() { "truncated: " } else { "" };
                    return Err(bad(format!("{cut}PCD ascii point {i}: {} values, expected {cols}", toks.len())));
                }
                let mut vals = [0f64; 4];
                let wanted = [Some(map.xyz[0]), Some(map.xyz[1]), Some(map.xyz[2]), map.intensity];
                for (slot, k) in wanted.iter().enumerate() {
                    if let Some(k) = *k {
                        let t = toks[col_of[k]];
                        vals[slot] =
                            t.parse::<f64>().map_err(|_| bad(format!("PCD ascii point {i}: `{t}` is not a number")))?;
                    }
                }
                out.push(Point::new(vals[0] as f32, vals[1] as f32, vals[2] as f32, vals[3] as f32));
            }
        }
        PcdEncoding::Binary => {
            for i in 0..n {
                let r = &data[i * rec..(i + 1) * rec];
                out.push(point_from(&|k| fields[k].scalar.decode(&r[fields[k].offset..], true)));
            }
        }
        PcdEncoding::BinaryCompressed => {
            let word = |o: usize| -> Result<usize> {
                let b = data
                    .get(o..o + 4)
                    .ok_or_else(|| bad("truncated: PCD binary_compressed data has no size header".into()))?;
                Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            };
            let (csize, usize_) = (word(0)?, word(4)?);
            if usize_ != data_bytes {
                return Err(bad(format!(
                    "PCD binary_compressed: uncompressed size {usize_} ≠ {n} points × {rec} bytes"
                )));
            }
            let comp = data
                .get(8..8usize.saturating_add(csize))
                .ok_or_else(|| bad(format!("truncated: PCD compressed block of {csize} bytes is cut short")))?;
            let raw = lzf::decompress(comp, usize_).map_err(|e| bad(format!("PCD binary_compressed: {e}")))?;
            // Fields are stored one after another: field k occupies n * size * count bytes.
            let mut starts = Vec::with_capacity(fields.len());
            let mut s = 0;
            for f in &fields {
                starts.push(s);
                // within `data_bytes`, checked above
                s += n * f.scalar.size() * f.count;
            }
            for i in 0..n {
                out.push(point_from(&|k| {
                    let f = &fields[k];
                    f.scalar.decode(&raw[starts[k] + i * f.scalar.size() * f.count..], true)
                }));
            }
        }
    }
    let info = ReadInfo {
        format: Format::Pcd(encoding),
        points_in_file: n,
        dropped_non_finite: 0,
        has_intensity: map.intensity.is_some(),
        fields: fields.into_iter().map(|f| f.name).collect(),
    };
    Ok((PointCloud::new(out), info))
}

/// Encodes a cloud as PCD with fields x y z intensity (F4).
pub(super) fn encode(cloud: &PointCloud, encoding: PcdEncoding) -> Vec<u8> {
    let n = cloud.len();
    let mut out = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n\
         TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n"
    )
    .into_bytes();
    match encoding {
        PcdEncoding::Ascii => {
            for p in &cloud.points {
                out.extend_from_slice(format!("{} {} {} {}\n", p.x, p.y, p.z, p.intensity).as_bytes());
            }
        }
        PcdEncoding::Binary => out.extend_from_slice(cloud.as_bytes()),
        PcdEncoding::BinaryCompressed => {
            let mut soa = Vec::with_capacity(n * 16);
            for k in 0..4 {
                for p in &cloud.points {
                    let v = [p.x, p.y, p.z, p.intensity][k];
                    soa.extend_from_slice(&v.to_le_bytes());
                }
            }
            let comp = lzf::compress(&soa);
            out.extend_from_slice(&(comp.len() as u32).to_le_bytes());
            out.extend_from_slice(&(soa.len() as u32).to_le_bytes());
            out.extend_from_slice(&comp);
        }
    }
    out
}
