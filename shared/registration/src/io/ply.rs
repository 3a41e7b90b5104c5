//! PLY (Stanford polygon format): the `vertex` element's x, y, z and intensity, in `ascii`,
//! `binary_little_endian` or `binary_big_endian`. Other elements (faces, ...) are skipped.

use std::path::Path;

use super::{FieldMap, Format, ReadInfo, Scalar};
use crate::{Error, Point, PointCloud, Result};

/// The PLY encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyEncoding {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

impl std::fmt::Display for PlyEncoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PlyEncoding::Ascii => "ascii",
            PlyEncoding::BinaryLittleEndian => "binary_little_endian",
            PlyEncoding::BinaryBigEndian => "binary_big_endian",
        })
    }
}

enum Prop {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

fn scalar(t: &str) -> Option<Scalar> {
    Some(match t {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

pub(super) fn parse(path: &Path, bytes: &[u8]) -> Result<(PointCloud, ReadInfo)> {
    let bad = |what: String| Error::format(path, what);
    let mut pos = 0;
    let next_line = |pos: &mut usize| -> Result<String> {
        let end = bytes[*pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| *pos + e)
            .ok_or_else(|| bad("truncated PLY header: no end_header".into()))?;
        let line = String::from_utf8_lossy(&bytes[*pos..end]).trim().to_string();
        *pos = end + 1;
        Ok(line)
    };
    if next_line(&mut pos)? != "ply" {
        return Err(bad("not a PLY file: first line is not `ply`".into()));
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let line = next_line(&mut pos)?;
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            [] => {}
            ["end_header"] => break,
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _] => {
                encoding = Some(match *f {
                    "ascii" => PlyEncoding::Ascii,
                    "binary_little_endian" => PlyEncoding::BinaryLittleEndian,
                    "binary_big_endian" => PlyEncoding::BinaryBigEndian,
                    _ => return Err(bad(format!("PLY header: unknown format `{f}`"))),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| bad(format!("PLY header: element `{name}` count `{count}` is not a number")))?,
                props: Vec::new(),
            }),
            ["property", "list", ct, it, name] => {
                let (c, i) = (scalar(ct), scalar(it));
                let (Some(c), Some(i)) = (c, i) else {
                    return Err(bad(format!("PLY header: unknown list types `{ct} {it}`")));
                };
                elements
                    .last_mut()
                    .ok_or_else(|| bad("PLY header: property before any element".into()))?
                    .props
                    .push(Prop::List(name.to_string(), c, i));
            }
            ["property", ty, name] => {
                let s = scalar(ty).ok_or_else(|| bad(format!("PLY header: unknown property type `{ty}`")))?;
                elements
                    .last_mut()
                    .ok_or_else(|| bad("PLY header: property before any element".into()))?
                    .props
                    .push(Prop::Scalar(name.to_string(), s));
            }
            _ => return Err(bad(format!("PLY header: cannot read line `{line}`"))),
        }
    }
    let encoding = encoding.ok_or_else(|| bad("PLY header: no format line".into()))?;
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| bad("PLY file has no `vertex` element".into()))?;
    let names: Vec<String> = elements[vi]
        .props
        .iter()
        .map(|p| match p {
            Prop::Scalar(n, _) | Prop::List(n, _, _) => n.clone(),
        })
        .collect();
    let map = FieldMap::find(path, &names)?;
    let nv = elements[vi].count;
    let data = &bytes[pos..];
    // the declared counts against the bytes present, before any allocation: a binary record takes
    // at least its scalars and list counts, an ascii one a token and a separator per property
    let least = elements.iter().take(vi + 1).try_fold(0usize, |acc, e| {
        let rec: usize = e
            .props
            .iter()
            .map(|p| match (p, encoding) {
                (_, PlyEncoding::Ascii) => 2,
                (Prop::Scalar(_, s), _) => s.size(),
                (Prop::List(_, c, _), _) => c.size(),
            })
            .sum();
        e.count.checked_mul(rec).and_then(|b| acc.checked_add(b))
    });
    let slack = usize::from(encoding == PlyEncoding::Ascii);
    match least {
        Some(b) if b <= data.len() + slack => {}
        _ => {
            return Err(bad(format!(
                "truncated: the header declares {nv} vertices (and the elements before them), the body holds {} bytes",
                data.len()
            )));
        }
    }
    if elements[vi].props.is_empty() {
        return Err(bad("PLY `vertex` element has no properties".into()));
    }
    let mut out = Vec::with_capacity(nv);
    match encoding {
        PlyEncoding::Ascii => {
            let text = std::str::from_utf8(data).map_err(|_| bad("PLY ascii body is not text".into()))?;
            let mut toks = text.split_whitespace();
            for (ei, e) in elements.iter().enumerate().take(vi + 1).filter(|(_, e)| !e.props.is_empty()) {
                for i in 0..e.count {
                    let mut vals = vec![0f64; e.props.len()];
                    for (k, p) in e.props.iter().enumerate() {
                        let mut num = || -> Result<f64> {
                            let t = toks.next().ok_or_else(|| {
                                bad(format!("truncated: PLY ascii body ends in `{}` {i} of {}", e.name, e.count))
                            })?;
                            t.parse::<f64>()
                                .map_err(|_| bad(format!("PLY ascii `{}` {i}: `{t}` is not a number", e.name)))
                        };
                        match p {
                            Prop::Scalar(..) => vals[k] = num()?,
                            Prop::List(..) => {
                                let c = num()? as usize;
                                for _ in 0..c {
                                    num()?;
                                }
                            }
                        }
                    }
                    if ei == vi {
                        out.push(point(&map, &vals));
                    }
                }
            }
        }
        PlyEncoding::BinaryLittleEndian | PlyEncoding::BinaryBigEndian => {
            let little = encoding == PlyEncoding::BinaryLittleEndian;
            let mut off = 0usize;
            for (ei, e) in elements.iter().enumerate().take(vi + 1).filter(|(_, e)| !e.props.is_empty()) {
                let mut vals = vec![0f64; e.props.len()];
                for i in 0..e.count {
                    for (k, p) in e.props.iter().enumerate() {
                        let mut take = |s: Scalar| -> Result<f64> {
                            let b = data.get(off..off + s.size()).ok_or_else(|| {
                                bad(format!(
                                    "truncated: PLY binary body ends in `{}` {i} of {} ({} bytes after the header)",
                                    e.name,
                                    e.count,
                                    data.len()
                                ))
                            })?;
                            off += s.size();
                            Ok(s.decode(b, little))
                        };
                        match p {
                            Prop::Scalar(_, s) => vals[k] = take(*s)?,
                            Prop::List(_, c, s) => {
                                let n = take(*c)? as usize;
                                for _ in 0..n {
                                    take(*s)?;
                                }
                            }
                        }
                    }
                    if ei == vi {
                        out.push(point(&map, &vals));
                    }
                }
            }
        }
    }
    let info = ReadInfo {
        format: Format::Ply(encoding),
        points_in_file: nv,
        dropped_non_finite: 0,
        has_intensity: map.intensity.is_some(),
        fields: names,
    };
    Ok((PointCloud::new(out), info))
}

fn point(map: &FieldMap, vals: &[f64]) -> Point {
    Point::new(
        vals[map.xyz[0]] as f32,
        vals[map.xyz[1]] as f32,
        vals[map.xyz[2]] as f32,
        map.intensity.map(|k| vals[k] as f32).unwrap_or(0.0),
    )
}

/// Encodes a cloud as PLY with float properties x y z intensity.
pub(super) fn encode(cloud: &PointCloud, encoding: PlyEncoding) -> Vec<u8> {
    let mut out = format!(
        "ply\nformat {encoding} 1.0\ncomment written by fastreg\nelement vertex {}\nproperty float x\n\
         property float y\nproperty float z\nproperty float intensity\nend_header\n",
        cloud.len()
    )
    .into_bytes();
    match encoding {
        PlyEncoding::Ascii => {
            for p in &cloud.points {
                out.extend_from_slice(format!("{} {} {} {}\n", p.x, p.y, p.z, p.intensity).as_bytes());
            }
        }
        PlyEncoding::BinaryLittleEndian => out.extend_from_slice(cloud.as_bytes()),
        PlyEncoding::BinaryBigEndian => {
            for p in &cloud.points {
                for v in [p.x, p.y, p.z, p.intensity] {
                    out.extend_from_slice(&v.to_be_bytes());
                }
            }
        }
    }
    out
}
