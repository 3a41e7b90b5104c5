//! The vehicle link's frame: versioned, little-endian, checksummed; nothing in it is trusted until
//! [`decode`] has checked magic, version, declared length, CRC-32, the header, every count against
//! the fixed shapes, and finiteness.
//!
//! ```text
//! frame   = magic "FRLK" | version u16 | length u32 (whole frame, CRC included)
//!         | header_len u32 | header [header_len] | payload | crc32 u32 (IEEE, over every byte before it)
//! header  = Header, bincode 2 (serde; little-endian, fixed-width integers, at most MAX_HEADER bytes):
//!           boot (sender's session id), seq, sent_ns (sender CLOCK_REALTIME at send),
//!           vehicle (sender's name), and the body's header:
//!           Features { agent, frame (the sensor's frame number), keypoints, dim, precision,
//!                      stamps_ns [4] (sensor, ingest, encoder in, encoder out; sender realtime,
//!                      0 = absent), gt_world_from_sensor (12 × f64, optional),
//!                      gnss (world xyz 3 × f64 and its 1σ f32, optional) }
//!         | Hello { echoes: (vehicle, peer_sent_ns, received_ns) × at most MAX_ECHOES }
//! payload = features only: xyz [keypoints × 3] | features [keypoints × dim], raw f16 (default) or f32
//! ```
//! A hello carries, for every peer heard from, that peer's last hello send time and our receive
//! time, so the peer can estimate the clock offset NTP-style (the link's clock module).

use half::f16;
use serde::{Deserialize, Serialize};

pub const MAGIC: &[u8; 4] = b"FRLK";
/// Version 3: a bincode header (with the sender's GNSS position) and a raw payload.
pub const VERSION: u16 = 3;
/// The keypoint counts a frame may carry and the width it must (the local bus's bounds, semantics §1).
pub const MIN_KEYPOINTS: usize = crate::MIN_KEYPOINTS;
pub const MAX_KEYPOINTS: usize = crate::MAX_KEYPOINTS;
pub const DIM: usize = crate::FEATURE_DIM;
pub const MAX_NAME: usize = 31;
pub const MAX_ECHOES: usize = crate::MAX_LINK_PEERS;
/// The largest header a receiver decodes (a hello of [`MAX_ECHOES`] full names is about 1 kB).
pub const MAX_HEADER: usize = 2048;
/// magic, version, length, header length.
const PREFIX: usize = 4 + 2 + 4 + 4;
/// The largest frame a receiver looks at (an f32 frame of 2048 keypoints is ~1.07 MB).
pub const MAX_FRAME: usize = PREFIX + MAX_HEADER + MAX_KEYPOINTS * (3 + DIM) * 4 + 4;

/// Feature and keypoint precision on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// IEEE half: 2 bytes per value (relative error ≤ 2⁻¹¹).
    #[default]
    F16,
    /// Lossless.
    F32,
}

impl Precision {
    fn bytes(self) -> usize {
        match self {
            Precision::F16 => 2,
            Precision::F32 => 4,
        }
    }
}

/// What every frame starts with.
#[derive(Clone, Debug, PartialEq)]
pub struct Envelope {
    pub boot: u64,
    pub seq: u64,
    pub sent_ns: i64,
    pub vehicle: String,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Features {
    pub agent: u32,
    pub frame: u64,
    /// Sender realtime (ns) of sensor, ingest, encoder in, encoder out; 0 where unknown.
    pub stamps_ns: [i64; 4],
    pub gt_world_from_sensor: Option<[f64; 12]>,
    /// The sensor's GNSS world position and its 1σ (m), as `Header::gnss` has it.
    pub gnss: Option<([f64; 3], f32)>,
    /// `n × 3` and `n × DIM` for n keypoints, row-major.
    pub xyz: Vec<f32>,
    pub features: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Echo {
    pub vehicle: String,
    pub peer_sent_ns: i64,
    pub received_ns: i64,
}

// One frame is decoded per message received and its payload is on the heap: a boxed variant would
// save 200-odd bytes of stack for an allocation per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum Body {
    Features(Features),
    Hello(Vec<Echo>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub envelope: Envelope,
    pub body: Body,
}

/// The serialised header: the envelope and the body without its payload.
#[derive(Serialize, Deserialize)]
struct Header {
    boot: u64,
    seq: u64,
    sent_ns: i64,
    vehicle: String,
    body: BodyHeader,
}

#[derive(Serialize, Deserialize)]
enum BodyHeader {
    Features {
        agent: u32,
        frame: u64,
        keypoints: u16,
        dim: u16,
        precision: Precision,
        stamps_ns: [i64; 4],
        gt_world_from_sensor: Option<[f64; 12]>,
        gnss: Option<([f64; 3], f32)>,
    },
    Hello {
        echoes: Vec<Echo>,
    },
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("frame of {0} bytes exceeds the {MAX_FRAME}-byte limit")]
    Oversized(usize),
    #[error("truncated at byte {at} of {len} (reading {what})")]
    Truncated { at: usize, len: usize, what: &'static str },
    #[error("bad magic {0:02x?}")]
    Magic([u8; 4]),
    #[error("wire version {0} (this build reads {VERSION})")]
    Version(u16),
    #[error("header: {0}")]
    Header(String),
    #[error("declared length {declared} but {actual} bytes arrived")]
    Length { declared: usize, actual: usize },
    #[error("checksum {got:08x}, computed {want:08x}")]
    Checksum { got: u32, want: u32 },
    #[error("{what}: {got} (expected {want})")]
    Shape { what: &'static str, got: usize, want: usize },
    #[error("keypoints: {0} (expected {MIN_KEYPOINTS}..={MAX_KEYPOINTS})")]
    Keypoints(usize),
    #[error("vehicle name is not a short [a-z0-9_-] name")]
    Name,
    #[error("{0} is not finite")]
    NotFinite(&'static str),
    #[error("{0} trailing bytes")]
    Trailing(usize),
    #[error("not a features frame")]
    Kind,
}

/// A valid vehicle name: 1–31 of `[a-z0-9_-]` (also a zenoh key chunk and a certificate CN).
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_NAME
        && s.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_little_endian().with_fixed_int_encoding().with_limit::<MAX_HEADER>()
}

fn put_reals(out: &mut Vec<u8>, v: &[f32], p: Precision) {
    match p {
        Precision::F16 => v.iter().for_each(|&x| out.extend_from_slice(&f16::from_f32(x).to_bits().to_le_bytes())),
        Precision::F32 => v.iter().for_each(|&x| out.extend_from_slice(&x.to_le_bytes())),
    }
}

fn get_reals(b: &[u8], p: Precision, what: &'static str) -> Result<Vec<f32>, WireError> {
    let v: Vec<f32> = match p {
        Precision::F16 => {
            b.chunks_exact(2).map(|c| f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32()).collect()
        }
        Precision::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
    };
    if v.iter().all(|x| x.is_finite()) { Ok(v) } else { Err(WireError::NotFinite(what)) }
}

/// Encodes a frame. Never panics; names longer than [`MAX_NAME`] and echoes beyond
/// [`MAX_ECHOES`] are cut (callers validate names at configuration time).
pub fn encode(frame: &Frame, precision: Precision) -> Vec<u8> {
    let cut = |s: &str| s.chars().take(MAX_NAME).collect::<String>();
    let e = &frame.envelope;
    let body = match &frame.body {
        Body::Features(f) => BodyHeader::Features {
            agent: f.agent,
            frame: f.frame,
            keypoints: (f.xyz.len() / 3) as u16,
            dim: if f.xyz.is_empty() { 0 } else { (f.features.len() / (f.xyz.len() / 3)) as u16 },
            precision,
            stamps_ns: f.stamps_ns,
            gt_world_from_sensor: f.gt_world_from_sensor,
            gnss: f.gnss,
        },
        Body::Hello(echoes) => BodyHeader::Hello {
            echoes: echoes.iter().take(MAX_ECHOES).map(|x| Echo { vehicle: cut(&x.vehicle), ..x.clone() }).collect(),
        },
    };
    let header = Header { boot: e.boot, seq: e.seq, sent_ns: e.sent_ns, vehicle: cut(&e.vehicle), body };
    // a header of valid names and at most MAX_ECHOES echoes fits the limit; an encoding error
    // (none is possible for these types) leaves an empty header, which every receiver refuses
    let h = bincode::serde::encode_to_vec(&header, config()).unwrap_or_default();
    let reals = match &frame.body {
        Body::Features(f) => f.xyz.len() + f.features.len(),
        Body::Hello(_) => 0,
    };
    let mut out = Vec::with_capacity(PREFIX + h.len() + reals * precision.bytes() + 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&[0; 4]); // length, patched below
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    if let Body::Features(f) = &frame.body {
        put_reals(&mut out, &f.xyz, precision);
        put_reals(&mut out, &f.features, precision);
    }
    let len = (out.len() + 4) as u32;
    out[6..10].copy_from_slice(&len.to_le_bytes());
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

fn le<const N: usize>(b: &[u8], at: usize, what: &'static str) -> Result<[u8; N], WireError> {
    b.get(at..at + N).and_then(|s| s.try_into().ok()).ok_or(WireError::Truncated {
        at: at.min(b.len()),
        len: b.len(),
        what,
    })
}

/// Decodes and checks a frame received from the network.
pub fn decode(b: &[u8]) -> Result<Frame, WireError> {
    if b.len() > MAX_FRAME {
        return Err(WireError::Oversized(b.len()));
    }
    let magic = le::<4>(b, 0, "magic")?;
    if &magic != MAGIC {
        return Err(WireError::Magic(magic));
    }
    let version = u16::from_le_bytes(le(b, 4, "version")?);
    if version != VERSION {
        return Err(WireError::Version(version));
    }
    let declared = u32::from_le_bytes(le(b, 6, "length")?) as usize;
    if declared != b.len() {
        return Err(WireError::Length { declared, actual: b.len() });
    }
    if b.len() < PREFIX + 4 {
        return Err(WireError::Truncated { at: b.len(), len: b.len(), what: "checksum" });
    }
    let (content, tail) = b.split_at(b.len() - 4);
    let got = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
    let want = crc32fast::hash(content);
    if got != want {
        return Err(WireError::Checksum { got, want });
    }
    let header_len = u32::from_le_bytes(le(content, 10, "header length")?) as usize;
    if header_len > MAX_HEADER {
        return Err(WireError::Shape { what: "header bytes", got: header_len, want: MAX_HEADER });
    }
    let Some(hb) = content.get(PREFIX..PREFIX + header_len) else {
        return Err(WireError::Truncated { at: content.len(), len: content.len(), what: "header" });
    };
    let (h, used): (Header, usize) =
        bincode::serde::decode_from_slice(hb, config()).map_err(|e| WireError::Header(e.to_string()))?;
    if used != header_len {
        return Err(WireError::Header(format!("{} of {header_len} bytes unread", header_len - used)));
    }
    if !valid_name(&h.vehicle) {
        return Err(WireError::Name);
    }
    let payload = &content[PREFIX + header_len..];
    let envelope = Envelope { boot: h.boot, seq: h.seq, sent_ns: h.sent_ns, vehicle: h.vehicle };
    let body = match h.body {
        BodyHeader::Features { agent, frame, keypoints, dim, precision, stamps_ns, gt_world_from_sensor, gnss } => {
            let (n, dim) = (keypoints as usize, dim as usize);
            if !crate::keypoints_in_range(n) {
                return Err(WireError::Keypoints(n));
            }
            if dim != DIM {
                return Err(WireError::Shape { what: "feature width", got: dim, want: DIM });
            }
            if gt_world_from_sensor.is_some_and(|g| !g.iter().all(|v| v.is_finite())) {
                return Err(WireError::NotFinite("ground truth"));
            }
            if gnss.is_some_and(|(p, s)| !(p.iter().all(|v| v.is_finite()) && s.is_finite() && s > 0.0)) {
                return Err(WireError::NotFinite("GNSS position or its error"));
            }
            let split = n * 3 * precision.bytes();
            let want = split + n * dim * precision.bytes();
            if payload.len() < want {
                return Err(WireError::Truncated { at: content.len(), len: content.len(), what: "payload" });
            }
            if payload.len() > want {
                return Err(WireError::Trailing(payload.len() - want));
            }
            let xyz = get_reals(&payload[..split], precision, "keypoints")?;
            let features = get_reals(&payload[split..], precision, "features")?;
            Body::Features(Features { agent, frame, stamps_ns, gt_world_from_sensor, gnss, xyz, features })
        }
        BodyHeader::Hello { echoes } => {
            if echoes.len() > MAX_ECHOES {
                return Err(WireError::Shape { what: "echoes", got: echoes.len(), want: MAX_ECHOES });
            }
            if !echoes.iter().all(|x| valid_name(&x.vehicle)) {
                return Err(WireError::Name);
            }
            if !payload.is_empty() {
                return Err(WireError::Trailing(payload.len()));
            }
            Body::Hello(echoes)
        }
    };
    Ok(Frame { envelope, body })
}

/// Keypoints and features as a receiver gets them: encoded at `precision` and decoded (what the
/// evaluation uses to measure the wire's effect on recall).
pub fn through_wire(xyz: &[f32], features: &[f32], precision: Precision) -> Result<(Vec<f32>, Vec<f32>), WireError> {
    let f = Frame {
        envelope: Envelope { boot: 0, seq: 0, sent_ns: 0, vehicle: "eval".into() },
        body: Body::Features(Features {
            agent: 0,
            frame: 0,
            stamps_ns: [0; 4],
            gt_world_from_sensor: None,
            gnss: None,
            xyz: xyz.to_vec(),
            features: features.to_vec(),
        }),
    };
    match decode(&encode(&f, precision))?.body {
        Body::Features(g) => Ok((g.xyz, g.features)),
        Body::Hello(_) => Err(WireError::Kind),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(gt: bool) -> Frame {
        let xyz: Vec<f32> = (0..MAX_KEYPOINTS * 3).map(|i| (i as f32 * 0.37).sin() * 40.0).collect();
        let features: Vec<f32> = (0..MAX_KEYPOINTS * DIM).map(|i| (i as f32 * 0.011).cos() * 3.0).collect();
        Frame {
            envelope: Envelope { boot: 7, seq: 42, sent_ns: 1_700_000_000_123_456_789, vehicle: "veh-b".into() },
            body: Body::Features(Features {
                agent: 1,
                frame: 9,
                stamps_ns: [1, 2, 3, 4],
                gt_world_from_sensor: gt.then_some([1.0, 0.0, 0.0, 5.0, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 1.0, 0.5]),
                gnss: gt.then_some(([5.8, -3.1, 0.4], 2.0)),
                xyz,
                features,
            }),
        }
    }

    #[test]
    fn f32_round_trips_exactly_and_f16_within_half_precision() {
        let f = features(true);
        let b = encode(&f, Precision::F32);
        assert_eq!(decode(&b).expect("f32"), f);
        let b16 = encode(&f, Precision::F16);
        assert!(b16.len() < b.len() * 55 / 100, "{} vs {}", b16.len(), b.len());
        let (Body::Features(a), Body::Features(g)) = (&f.body, decode(&b16).expect("f16").body) else { panic!("kind") };
        for (x, y) in a.xyz.iter().zip(&g.xyz).chain(a.features.iter().zip(&g.features)) {
            assert!((x - y).abs() <= x.abs() * 4.9e-4 + 1e-7, "{x} vs {y}");
        }
        assert_eq!(g.gt_world_from_sensor, a.gt_world_from_sensor);
        assert_eq!(g.gnss, a.gnss);
        // a GNSS position that is not finite, or an error that is not positive, is refused
        for bad in [([f64::NAN, 0.0, 0.0], 2.0), ([0.0; 3], 0.0), ([0.0; 3], f32::INFINITY)] {
            let mut c = f.clone();
            if let Body::Features(x) = &mut c.body {
                x.gnss = Some(bad);
            }
            assert_eq!(decode(&encode(&c, Precision::F16)), Err(WireError::NotFinite("GNSS position or its error")));
        }
        let hello = Frame {
            envelope: Envelope { boot: 1, seq: 2, sent_ns: 3, vehicle: "a".into() },
            body: Body::Hello(vec![Echo { vehicle: "b".into(), peer_sent_ns: 10, received_ns: 12 }]),
        };
        assert_eq!(decode(&encode(&hello, Precision::F16)).expect("hello"), hello);
    }

    #[test]
    fn through_wire_returns_what_a_receiver_decodes() {
        let Body::Features(f) = features(false).body else { panic!("kind") };
        let (x16, f16s) = through_wire(&f.xyz, &f.features, Precision::F16).expect("f16");
        assert_eq!((x16.len(), f16s.len()), (f.xyz.len(), f.features.len()));
        assert!(f.features.iter().zip(&f16s).any(|(a, b)| a != b), "float16 rounds");
        assert!(f.features.iter().zip(&f16s).all(|(a, b)| (a - b).abs() <= a.abs() * 4.9e-4 + 1e-7));
        let (x32, f32s) = through_wire(&f.xyz, &f.features, Precision::F32).expect("f32");
        assert_eq!((x32, f32s), (f.xyz.clone(), f.features.clone()));
        assert!(through_wire(&f.xyz[..30], &f.features[..10 * DIM], Precision::F16).is_err(), "wrong shape");
    }

    #[test]
    fn every_corruption_is_an_error_not_a_panic() {
        let b = encode(&features(false), Precision::F16);
        // any single flipped byte
        for i in (0..b.len()).step_by(97).chain([0, 5, 6, 8, 12, b.len() - 1]) {
            let mut c = b.clone();
            c[i] ^= 0x5a;
            assert!(decode(&c).is_err(), "flip at {i}");
        }
        // every truncation
        for n in [0, 3, 11, 15, 40, b.len() / 2, b.len() - 1] {
            assert!(decode(&b[..n]).is_err(), "cut at {n}");
        }
        assert_eq!(decode(&vec![0u8; MAX_FRAME + 1]), Err(WireError::Oversized(MAX_FRAME + 1)));
        let mut long = b.clone();
        long.extend_from_slice(&[0; 8]);
        assert!(matches!(decode(&long), Err(WireError::Length { .. })));
    }

    #[test]
    fn frames_carry_any_keypoint_count_in_range() {
        for n in [MIN_KEYPOINTS, 512, 1024] {
            let mut f = features(false);
            let Body::Features(x) = &mut f.body else { panic!("kind") };
            x.xyz.truncate(n * 3);
            x.features.truncate(n * DIM);
            assert_eq!(decode(&encode(&f, Precision::F32)).expect("in range"), f, "{n} keypoints");
        }
        let b = encode(&features(false), Precision::F32);
        assert!(b.len() <= MAX_FRAME && b.len() <= 2 << 20, "{} bytes", b.len());
    }

    #[test]
    fn a_well_formed_frame_of_the_wrong_shape_or_with_nan_is_refused() {
        let mut f = features(false);
        let Body::Features(x) = &mut f.body else { panic!("kind") };
        x.xyz.truncate(40 * 3);
        x.features.truncate(40 * DIM);
        assert_eq!(decode(&encode(&f, Precision::F16)), Err(WireError::Keypoints(40)));
        let mut f = features(false);
        let Body::Features(x) = &mut f.body else { panic!("kind") };
        x.features[77] = f32::NAN;
        assert_eq!(decode(&encode(&f, Precision::F32)), Err(WireError::NotFinite("features")));
        // f16 overflow becomes infinity, which is refused too
        let Body::Features(x) = &mut f.body else { panic!("kind") };
        x.features[77] = 1e6;
        assert_eq!(decode(&encode(&f, Precision::F16)), Err(WireError::NotFinite("features")));
        let mut f = features(false);
        f.envelope.vehicle = "Bad Name".into();
        assert_eq!(decode(&encode(&f, Precision::F16)), Err(WireError::Name));
    }

    /// A checksummed frame whose header is `h` (what an attacker with a valid CRC can send).
    fn with_header(h: &[u8]) -> Vec<u8> {
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&VERSION.to_le_bytes());
        b.extend_from_slice(&((PREFIX + h.len() + 4) as u32).to_le_bytes());
        b.extend_from_slice(&(h.len() as u32).to_le_bytes());
        b.extend_from_slice(h);
        let crc = crc32fast::hash(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b
    }

    #[test]
    fn hostile_headers_are_refused_before_any_allocation() {
        // boot, seq, sent_ns, then a vehicle name claiming 2⁴⁰ bytes
        let mut h = vec![0u8; 24];
        h.extend_from_slice(&(1u64 << 40).to_le_bytes());
        assert!(matches!(decode(&with_header(&h)), Err(WireError::Header(_))));
        // a header length beyond the limit, and one beyond the bytes present
        let mut b = with_header(&[0; 8]);
        b[10..14].copy_from_slice(&(MAX_HEADER as u32 + 1).to_le_bytes());
        let n = b.len();
        let crc = crc32fast::hash(&b[..n - 4]);
        b[n - 4..].copy_from_slice(&crc.to_le_bytes());
        assert!(matches!(decode(&b), Err(WireError::Shape { what: "header bytes", .. })));
        b[10..14].copy_from_slice(&200u32.to_le_bytes());
        let crc = crc32fast::hash(&b[..n - 4]);
        b[n - 4..].copy_from_slice(&crc.to_le_bytes());
        assert!(matches!(decode(&b), Err(WireError::Truncated { what: "header", .. })));
    }

    #[test]
    fn the_largest_hello_fits_the_header_limit() {
        let name = "a".repeat(MAX_NAME);
        let echoes = (0..MAX_ECHOES).map(|i| Echo { vehicle: name.clone(), peer_sent_ns: i as i64, received_ns: -1 });
        let hello = Frame {
            envelope: Envelope { boot: u64::MAX, seq: u64::MAX, sent_ns: i64::MIN, vehicle: name.clone() },
            body: Body::Hello(echoes.collect()),
        };
        assert_eq!(decode(&encode(&hello, Precision::F16)).expect("largest hello"), hello);
    }
}
