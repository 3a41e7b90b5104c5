//! The one validation of a received cloud or features message.

use crate::{
    FeatureRow, Header, LAYOUT_VERSION, MAX_CLOUD_POINTS, MAX_KEYPOINTS, MIN_KEYPOINTS, WirePoint, keypoints_in_range,
};

/// Why a message on an agent's service is refused (every receiver checks with [`check_cloud`] or
/// [`check_features`], and counts and logs what it drops).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Malformed {
    #[error("layout {0} (expected {LAYOUT_VERSION})")]
    Layout(u32),
    #[error("header names agent {named} on agent {service}'s service")]
    Agent { named: u32, service: u32 },
    #[error("{0} points (1..={MAX_CLOUD_POINTS} accepted)")]
    Points(usize),
    #[error("{0} rows ({MIN_KEYPOINTS}..={MAX_KEYPOINTS} accepted)")]
    Rows(usize),
    #[error("{what} {index} is not finite")]
    NotFinite { what: &'static str, index: usize },
    #[error(
        "GNSS position {xyz:?} ± {sigma_m} m (has_gnss {flag}): expected a flag of 0 or 1, and with 1 a finite position and a positive, finite error"
    )]
    Gnss { flag: u32, xyz: [f64; 3], sigma_m: f32 },
}

fn check_header(h: &Header, agent: u32) -> Result<(), Malformed> {
    if h.layout != LAYOUT_VERSION {
        return Err(Malformed::Layout(h.layout));
    }
    if h.agent != agent {
        return Err(Malformed::Agent { named: h.agent, service: agent });
    }
    let gnss_ok = match h.has_gnss {
        0 => true,
        1 => h.gnss_world_xyz_m.iter().all(|v| v.is_finite()) && h.gnss_sigma_m.is_finite() && h.gnss_sigma_m > 0.0,
        _ => false,
    };
    if !gnss_ok {
        return Err(Malformed::Gnss { flag: h.has_gnss, xyz: h.gnss_world_xyz_m, sigma_m: h.gnss_sigma_m });
    }
    Ok(())
}

/// Whether a cloud message on `agent`'s service is well formed.
pub fn check_cloud(h: &Header, pts: &[WirePoint], agent: u32) -> Result<(), Malformed> {
    check_header(h, agent)?;
    if pts.is_empty() || pts.len() > MAX_CLOUD_POINTS {
        return Err(Malformed::Points(pts.len()));
    }
    if let Some(index) = pts.iter().position(|p| ![p.x, p.y, p.z, p.intensity].iter().all(|v| v.is_finite())) {
        return Err(Malformed::NotFinite { what: "point", index });
    }
    Ok(())
}

/// Whether a features message on `agent`'s service is well formed.
pub fn check_features(h: &Header, rows: &[FeatureRow], agent: u32) -> Result<(), Malformed> {
    check_header(h, agent)?;
    if !keypoints_in_range(rows.len()) {
        return Err(Malformed::Rows(rows.len()));
    }
    if let Some(index) = rows.iter().position(|r| !r.f.iter().chain(&r.xyz).all(|v| v.is_finite())) {
        return Err(Malformed::NotFinite { what: "row", index });
    }
    Ok(())
}
