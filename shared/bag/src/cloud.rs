//! `sensor_msgs/PointCloud2` ⇄ [`PointCloud`]: fields are found by name and datatype, whatever the
//! driver's layout (`point_step` padding, extra fields such as ring and time, either byte order).

use fastreg_registration::{Point, PointCloud};

use crate::ros::{Header, PointCloud2, PointField};

/// `sensor_msgs/PointField` datatypes.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;

    /// Bytes of one value, `None` for an unknown datatype.
    pub fn size(t: u8) -> Option<usize> {
        match t {
            INT8 | UINT8 => Some(1),
            INT16 | UINT16 => Some(2),
            INT32 | UINT32 | FLOAT32 => Some(4),
            FLOAT64 => Some(8),
            _ => None,
        }
    }

    pub fn name(t: u8) -> &'static str {
        match t {
            INT8 => "INT8",
            UINT8 => "UINT8",
            INT16 => "INT16",
            UINT16 => "UINT16",
            INT32 => "INT32",
            UINT32 => "UINT32",
            FLOAT32 => "FLOAT32",
            FLOAT64 => "FLOAT64",
            _ => "unknown",
        }
    }
}

/// Field names taken as intensity, in order of preference.
const INTENSITY: [&str; 5] = ["intensity", "reflectance", "reflectivity", "remission", "i"];

/// What a cloud's conversion found besides the points.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudInfo {
    /// `width × height`.
    pub points_in_message: usize,
    /// Rows with a NaN or infinite coordinate (an organised sensor's no-returns), dropped.
    pub dropped_non_finite: usize,
    /// The field taken as intensity, if any (otherwise intensity is 0).
    pub intensity_field: Option<String>,
}

#[derive(Clone, Copy)]
struct Field {
    offset: usize,
    datatype: u8,
}

impl Field {
    fn read(self, row: &[u8], big: bool) -> f64 {
        let b = &row[self.offset..];
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }
            }};
        }
        match self.datatype {
            datatype::INT8 => f64::from(b[0] as i8),
            datatype::UINT8 => f64::from(b[0]),
            datatype::INT16 => f64::from(get!(i16, 2)),
            datatype::UINT16 => f64::from(get!(u16, 2)),
            datatype::INT32 => f64::from(get!(i32, 4)),
            datatype::UINT32 => f64::from(get!(u32, 4)),
            datatype::FLOAT32 => f64::from(get!(f32, 4)),
            _ => get!(f64, 8),
        }
    }
}

impl PointCloud2<'_> {
    fn field(&self, name: &str, coordinate: bool) -> Result<Option<Field>, String> {
        let Some(f) = self.fields.iter().find(|f| f.name == name) else { return Ok(None) };
        let Some(size) = datatype::size(f.datatype) else {
            return Err(format!("field `{name}` has unknown datatype {}", f.datatype));
        };
        if coordinate && !matches!(f.datatype, datatype::FLOAT32 | datatype::FLOAT64) {
            return Err(format!(
                "field `{name}` is {}: coordinates must be FLOAT32 or FLOAT64",
                datatype::name(f.datatype)
            ));
        }
        if f.count == 0 {
            return Err(format!("field `{name}` has count 0"));
        }
        if f.offset as usize + size > self.point_step as usize {
            return Err(format!(
                "field `{name}` ({} at offset {}) does not fit in point_step {}",
                datatype::name(f.datatype),
                f.offset,
                self.point_step
            ));
        }
        Ok(Some(Field { offset: f.offset as usize, datatype: f.datatype }))
    }

    /// The cloud's points (x, y, z and intensity when a field names one), rows with a non-finite
    /// coordinate dropped. The error says what in the layout is inconsistent.
    pub fn to_cloud(&self) -> Result<(PointCloud, CloudInfo), String> {
        let [x, y, z] = ["x", "y", "z"].map(|n| self.field(n, true));
        let (Some(x), Some(y), Some(z)) = (x?, y?, z?) else {
            let names: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
            return Err(format!("no x, y and z fields (fields: {names:?})"));
        };
        let mut intensity = None;
        for n in INTENSITY {
            if let Some(f) = self.field(n, false)? {
                intensity = Some((n, f));
                break;
            }
        }
        let (w, h, step, row) =
            (self.width as usize, self.height as usize, self.point_step as usize, self.row_step as usize);
        let row_len = w.checked_mul(step).ok_or("width × point_step overflows")?;
        if row < row_len {
            return Err(format!("row_step {row} is less than width {w} × point_step {step}"));
        }
        let expect = row.checked_mul(h).ok_or("row_step × height overflows")?;
        if self.data.len() != expect {
            return Err(format!(
                "data has {} bytes, but height {h} × row_step {row} is {expect} (width {w}, point_step {step})",
                self.data.len()
            ));
        }
        let big = self.is_bigendian;
        if w == 0 || h == 0 {
            // no points, however many empty rows the header claims
            let info = CloudInfo { points_in_message: 0, dropped_non_finite: 0, intensity_field: None };
            return Ok((PointCloud::new(Vec::new()), info));
        }
        let mut points = Vec::with_capacity(w * h);
        let mut dropped = 0;
        for r in 0..h {
            let line = &self.data[r * row..r * row + row_len];
            for row in line.chunks_exact(step.max(1)).take(w) {
                let p = [x.read(row, big), y.read(row, big), z.read(row, big)];
                let i = intensity.map_or(0.0, |(_, f)| f.read(row, big));
                let p32 = [p[0] as f32, p[1] as f32, p[2] as f32];
                if p32.iter().all(|v| v.is_finite()) {
                    let i = if i.is_finite() { i as f32 } else { 0.0 };
                    points.push(Point::new(p32[0], p32[1], p32[2], i));
                } else {
                    dropped += 1;
                }
            }
        }
        let info = CloudInfo {
            points_in_message: w * h,
            dropped_non_finite: dropped,
            intensity_field: intensity.map(|(n, _)| n.to_string()),
        };
        Ok((PointCloud::new(points), info))
    }
}

/// The x, y, z, intensity FLOAT32 layout (point_step 16) of a cloud, ready for [`PointCloud2::encode`].
pub fn encode_cloud(header: Header, cloud: &PointCloud) -> Vec<u8> {
    let f = |name: &str, offset| PointField { name: name.into(), offset, datatype: datatype::FLOAT32, count: 1 };
    let mut data = Vec::with_capacity(cloud.len() * 16);
    for p in &cloud.points {
        for v in [p.x, p.y, p.z, p.intensity] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    PointCloud2 {
        header,
        height: 1,
        width: cloud.len() as u32,
        fields: vec![f("x", 0), f("y", 4), f("z", 8), f("intensity", 12)],
        is_bigendian: false,
        point_step: 16,
        row_step: 16 * cloud.len() as u32,
        data: &data,
        is_dense: true,
    }
    .encode()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pc2<'a>(fields: Vec<PointField>, step: u32, w: u32, big: bool, data: &'a [u8]) -> PointCloud2<'a> {
        PointCloud2 {
            header: Header::default(),
            height: 1,
            width: w,
            fields,
            is_bigendian: big,
            point_step: step,
            row_step: step * w,
            data,
            is_dense: false,
        }
    }
    fn field(name: &str, offset: u32, datatype: u8) -> PointField {
        PointField { name: name.into(), offset, datatype, count: 1 }
    }

    #[test]
    fn float64_big_endian_with_u16_intensity_and_padding() {
        let mut data = Vec::new();
        for (p, i) in [([1.0f64, 2.0, 3.0], 7u16), ([f64::NAN, 0.0, 0.0], 1), ([-4.0, 5.5, 6.25], 65535)] {
            for v in p {
                data.extend_from_slice(&v.to_be_bytes());
            }
            data.extend_from_slice(&i.to_be_bytes());
            data.extend_from_slice(&[0xAA; 6]); // padding
        }
        let f = vec![field("x", 0, 8), field("y", 8, 8), field("z", 16, 8), field("intensity", 24, 4)];
        let (c, info) = pc2(f, 32, 3, true, &data).to_cloud().expect("converts");
        assert_eq!(info.points_in_message, 3);
        assert_eq!(info.dropped_non_finite, 1);
        assert_eq!(c.points, vec![Point::new(1.0, 2.0, 3.0, 7.0), Point::new(-4.0, 5.5, 6.25, 65535.0)]);
    }

    #[test]
    fn the_layout_errors_name_what_is_wrong() {
        let data = vec![0u8; 16 * 3];
        let f = || vec![field("x", 0, 7), field("y", 4, 7), field("z", 8, 7)];
        // data length against width × point_step
        let e = pc2(f(), 16, 4, false, &data).to_cloud().expect_err("short data");
        assert!(e.contains("data has 48 bytes") && e.contains("width 4"), "{e}");
        // a missing coordinate
        let e = pc2(vec![field("x", 0, 7)], 16, 3, false, &data).to_cloud().expect_err("no y");
        assert!(e.contains("no x, y and z"), "{e}");
        // an integer coordinate
        let e = pc2(vec![field("x", 0, 3), field("y", 4, 7), field("z", 8, 7)], 16, 3, false, &data)
            .to_cloud()
            .expect_err("int16 x");
        assert!(e.contains("INT16"), "{e}");
        // a field past point_step
        let e = pc2(vec![field("x", 0, 7), field("y", 4, 7), field("z", 14, 7)], 16, 3, false, &data)
            .to_cloud()
            .expect_err("z past the step");
        assert!(e.contains("point_step 16"), "{e}");
        // an unknown datatype
        let e = pc2(vec![field("x", 0, 9), field("y", 4, 7), field("z", 8, 7)], 16, 3, false, &data)
            .to_cloud()
            .expect_err("datatype 9");
        assert!(e.contains("unknown datatype 9"), "{e}");
        // four billion empty rows are no work (width 0, row_step 0)
        let mut m = pc2(f(), 16, 0, false, &[]);
        m.height = u32::MAX;
        m.row_step = 0;
        assert_eq!(m.to_cloud().expect("empty").0.len(), 0);
        // a huge width does not overflow or allocate
        let mut m = pc2(f(), 16, 3, false, &data);
        m.width = u32::MAX;
        m.row_step = u32::MAX;
        m.height = u32::MAX;
        assert!(m.to_cloud().is_err());
    }

    #[test]
    fn encoded_clouds_read_back() {
        let c = PointCloud::new(vec![Point::new(1.0, 2.0, 3.0, 0.5), Point::new(-1.0, 0.0, 9.0, 0.0)]);
        let bytes = encode_cloud(Header { stamp_ns: 3, frame_id: "agent_0".into() }, &c);
        let m = PointCloud2::decode(&bytes).expect("decodes");
        let (back, info) = m.to_cloud().expect("converts");
        assert_eq!(back.points, c.points);
        assert_eq!(info.intensity_field.as_deref(), Some("intensity"));
    }
}
