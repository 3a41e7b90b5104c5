//! The link's wire format, versioned, little-endian, checksummed; nothing in it is trusted until
//! [`decode`] has checked magic, version, kind, declared length, every count against the fixed
//! shapes, CRC-32 and finiteness.
//!
//! ```text
//! frame   = magic "FRLK" | version u16 | kind u8 | flags u8 | length u32 (whole frame, CRC included)
//!         | boot u64 (sender's session id) | seq u64 | sent_ns i64 (sender CLOCK_REALTIME at send)
//!         | name_len u8 | name [name_len] (sender's vehicle name)
//!         | body | crc32 u32 (IEEE, over every byte before it)
//! features = agent u32 | frame u64 (the sensor's frame number) | keypoints u16 | dim u16 | stamps_ns [4] i64 (sensor, ingest,
//!            encoder in, encoder out; sender realtime, 0 = absent) | [gt rows 12×f64 if flags.GT]
//!            | xyz [keypoints×3] | features [keypoints×dim], f16 (default) or f32 (flags.F32)
//! hello    = echoes u8 | echoes × (name_len u8, name, peer_sent_ns i64, received_ns i64)
//! ```
//! A hello carries, for every peer heard from, that peer's last hello send time and our receive
//! time, so the peer can estimate the clock offset NTP-style ([`crate::clock`]).

use half::f16;

pub const MAGIC: &[u8; 4] = b"FRLK";
pub const VERSION: u16 = 1;
pub const KIND_FEATURES: u8 = 1;
pub const KIND_HELLO: u8 = 2;
pub const FLAG_F32: u8 = 1;
pub const FLAG_GT: u8 = 2;
/// The keypoint counts a frame may carry and the width it must (the local bus's bounds, semantics §1).
pub const MIN_KEYPOINTS: usize = fastreg_messages::MIN_KEYPOINTS;
pub const MAX_KEYPOINTS: usize = fastreg_messages::MAX_KEYPOINTS;
pub const DIM: usize = fastreg_messages::FEATURE_DIM;
pub const MAX_NAME: usize = 31;
pub const MAX_ECHOES: usize = fastreg_messages::MAX_LINK_PEERS;
/// The largest frame a receiver looks at (an f32 frame of 2048 keypoints is ~1.07 MB).
pub const MAX_FRAME: usize =
    4 + 2 + 1 + 1 + 4 + 24 + 1 + MAX_NAME + 4 + 8 + 2 + 2 + 32 + 96 + MAX_KEYPOINTS * (3 + DIM) * 4 + 4;

/// Feature and keypoint precision on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize, serde::Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// IEEE half: 2 bytes per value (relative error ≤ 2⁻¹¹).
    #[default]
    F16,
    /// Lossless.
    F32,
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
    /// `n × 3` and `n × DIM` for n keypoints, row-major.
    pub xyz: Vec<f32>,
    pub features: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Echo {
    pub vehicle: String,
    pub peer_sent_ns: i64,
    pub received_ns: i64,
}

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
    #[error("unknown kind {0}")]
    Kind(u8),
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
}

/// A valid vehicle name: 1–31 of `[a-z0-9_-]` (also a zenoh key chunk and a certificate CN).
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_NAME
        && s.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn i64(&mut self, v: i64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn name(&mut self, s: &str) {
        let b = &s.as_bytes()[..s.len().min(MAX_NAME)];
        self.u8(b.len() as u8);
        self.0.extend_from_slice(b);
    }
    fn reals(&mut self, v: &[f32], p: Precision) {
        match p {
            Precision::F16 => v.iter().for_each(|&x| self.u16(f16::from_f32(x).to_bits())),
            Precision::F32 => v.iter().for_each(|&x| self.u32(x.to_bits())),
        }
    }
}

/// Encodes a frame. Panics never; a name longer than [`MAX_NAME`] is cut (callers validate names
/// at configuration time).
pub fn encode(frame: &Frame, precision: Precision) -> Vec<u8> {
    let reals = match &frame.body {
        Body::Features(f) => f.xyz.len() + f.features.len(),
        Body::Hello(_) => 0,
    };
    let mut w = Writer(Vec::with_capacity(256 + reals * 4));
    w.0.extend_from_slice(MAGIC);
    w.u16(VERSION);
    let (kind, mut flags) = match &frame.body {
        Body::Features(_) => (KIND_FEATURES, 0),
        Body::Hello(_) => (KIND_HELLO, 0),
    };
    if let Body::Features(f) = &frame.body {
        if precision == Precision::F32 {
            flags |= FLAG_F32;
        }
        if f.gt_world_from_sensor.is_some() {
            flags |= FLAG_GT;
        }
    }
    w.u8(kind);
    w.u8(flags);
    w.u32(0); // length, patched below
    let e = &frame.envelope;
    w.u64(e.boot);
    w.u64(e.seq);
    w.i64(e.sent_ns);
    w.name(&e.vehicle);
    match &frame.body {
        Body::Features(f) => {
            w.u32(f.agent);
            w.u64(f.frame);
            w.u16((f.xyz.len() / 3) as u16);
            w.u16(if f.xyz.is_empty() { 0 } else { (f.features.len() / (f.xyz.len() / 3)) as u16 });
            for &s in &f.stamps_ns {
                w.i64(s);
            }
            if let Some(gt) = &f.gt_world_from_sensor {
                gt.iter().for_each(|v| w.u64(v.to_bits()));
            }
            w.reals(&f.xyz, precision);
            w.reals(&f.features, precision);
        }
        Body::Hello(echoes) => {
            w.u8(echoes.len().min(MAX_ECHOES) as u8);
            for x in echoes.iter().take(MAX_ECHOES) {
                w.name(&x.vehicle);
                w.i64(x.peer_sent_ns);
                w.i64(x.received_ns);
            }
        }
    }
    let len = (w.0.len() + 4) as u32;
    w.0[8..12].copy_from_slice(&len.to_le_bytes());
    let crc = crc32fast::hash(&w.0);
    w.u32(crc);
    w.0
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], WireError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or(WireError::Truncated { at: self.at, len: self.b.len(), what })?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], WireError> {
        let s = self.take(N, what)?;
        let mut a = [0; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, WireError> {
        Ok(self.arr::<1>(what)?[0])
    }
    fn u16(&mut self, what: &'static str) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.arr(what)?))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.arr(what)?))
    }
    fn u64(&mut self, what: &'static str) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.arr(what)?))
    }
    fn i64(&mut self, what: &'static str) -> Result<i64, WireError> {
        Ok(i64::from_le_bytes(self.arr(what)?))
    }
    fn name(&mut self) -> Result<String, WireError> {
        let n = self.u8("name length")? as usize;
        if n > MAX_NAME {
            return Err(WireError::Name);
        }
        let s = std::str::from_utf8(self.take(n, "name")?).map_err(|_| WireError::Name)?;
        if !valid_name(s) {
            return Err(WireError::Name);
        }
        Ok(s.to_string())
    }
    fn reals(&mut self, n: usize, p: Precision, what: &'static str) -> Result<Vec<f32>, WireError> {
        let v: Vec<f32> = match p {
            Precision::F16 => self
                .take(n * 2, what)?
                .chunks_exact(2)
                .map(|c| f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
                .collect(),
            Precision::F32 => {
                self.take(n * 4, what)?.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
            }
        };
        if v.iter().all(|x| x.is_finite()) { Ok(v) } else { Err(WireError::NotFinite(what)) }
    }
}

/// Decodes and checks a frame received from the network.
pub fn decode(b: &[u8]) -> Result<Frame, WireError> {
    if b.len() > MAX_FRAME {
        return Err(WireError::Oversized(b.len()));
    }
    let mut r = Reader { b, at: 0 };
    let magic = r.arr::<4>("magic")?;
    if &magic != MAGIC {
        return Err(WireError::Magic(magic));
    }
    let version = r.u16("version")?;
    if version != VERSION {
        return Err(WireError::Version(version));
    }
    let kind = r.u8("kind")?;
    let flags = r.u8("flags")?;
    let declared = r.u32("length")? as usize;
    if declared != b.len() {
        return Err(WireError::Length { declared, actual: b.len() });
    }
    if b.len() < 16 {
        return Err(WireError::Truncated { at: b.len(), len: b.len(), what: "checksum" });
    }
    let (content, tail) = b.split_at(b.len() - 4);
    let got = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
    let want = crc32fast::hash(content);
    if got != want {
        return Err(WireError::Checksum { got, want });
    }
    let mut r = Reader { b: content, at: r.at };
    let envelope =
        Envelope { boot: r.u64("boot")?, seq: r.u64("seq")?, sent_ns: r.i64("sent time")?, vehicle: r.name()? };
    let body = match kind {
        KIND_FEATURES => {
            let agent = r.u32("agent")?;
            let frame = r.u64("frame")?;
            let n = r.u16("keypoints")? as usize;
            let dim = r.u16("dim")? as usize;
            if !fastreg_messages::keypoints_in_range(n) {
                return Err(WireError::Keypoints(n));
            }
            if dim != DIM {
                return Err(WireError::Shape { what: "feature width", got: dim, want: DIM });
            }
            let mut stamps_ns = [0i64; 4];
            for s in &mut stamps_ns {
                *s = r.i64("stamps")?;
            }
            let gt_world_from_sensor = if flags & FLAG_GT != 0 {
                let mut g = [0.0; 12];
                for v in &mut g {
                    *v = f64::from_bits(r.u64("ground truth")?);
                }
                if !g.iter().all(|v| v.is_finite()) {
                    return Err(WireError::NotFinite("ground truth"));
                }
                Some(g)
            } else {
                None
            };
            let p = if flags & FLAG_F32 != 0 { Precision::F32 } else { Precision::F16 };
            let xyz = r.reals(n * 3, p, "keypoints")?;
            let features = r.reals(n * dim, p, "features")?;
            Body::Features(Features { agent, frame, stamps_ns, gt_world_from_sensor, xyz, features })
        }
        KIND_HELLO => {
            let k = r.u8("echo count")? as usize;
            if k > MAX_ECHOES {
                return Err(WireError::Shape { what: "echoes", got: k, want: MAX_ECHOES });
            }
            let mut echoes = Vec::with_capacity(k);
            for _ in 0..k {
                echoes.push(Echo { vehicle: r.name()?, peer_sent_ns: r.i64("echo")?, received_ns: r.i64("echo")? });
            }
            Body::Hello(echoes)
        }
        k => return Err(WireError::Kind(k)),
    };
    if r.at != content.len() {
        return Err(WireError::Trailing(content.len() - r.at));
    }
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
            xyz: xyz.to_vec(),
            features: features.to_vec(),
        }),
    };
    match decode(&encode(&f, precision))?.body {
        Body::Features(g) => Ok((g.xyz, g.features)),
        Body::Hello(_) => Err(WireError::Kind(KIND_HELLO)),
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
        assert!(b.len() <= MAX_FRAME && b.len() <= crate::ZENOH_MAX_MESSAGE, "{} bytes", b.len());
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
}
