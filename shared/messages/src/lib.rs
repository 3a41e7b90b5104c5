//! Wire types of the fleet: `#[repr(C)]`, `ZeroCopySend`, with stable type names, so every process
//! maps the same bytes in shared memory (iceoryx2 0.10; `ARCHITECTURE.md` has the data flow).
//!
//! Services (one publish-subscribe service and an event service of the same name each):
//! - `fastreg/agent/<id>/cloud`: header + `[WirePoint]`, the voxelised cloud (ingest → encoder);
//! - `fastreg/agent/<id>/features`: header + `[FeatureRow]`, the keypoints (512 officially, 2048 by
//!   default, at most [`MAX_KEYPOINTS`]) with their self-attended features (encoder → matcher);
//! - `fastreg/pairs`: [`PairMsg`] (matcher → fusion);
//! - `fastreg/poses`: [`PoseMsg`] (fusion → consumers);
//! - `fastreg/demand`: [`DemandMsg`], the agents whose clouds the matcher needs encoded (matcher →
//!   encoder);
//! - `fastreg/link`: [`LinkStatusMsg`] (the zenoh link's peers, clock offsets and counters → `fastreg stats`).

use iceoryx2::prelude::*;

mod check;
mod codes;
mod config;
pub mod ipc;
pub mod log;
pub mod wire;

pub use check::{Malformed, check_cloud, check_features};
pub use codes::{Policy, Reason, Status};
pub use config::{ConfigError, EXIT_CONFIG, OrConfig, exit_status};

/// Bumped whenever a wire type changes; receivers drop messages of another layout.
pub const LAYOUT_VERSION: u32 = 3;
/// Feature width (semantics §1) and the keypoints per feature message, the network's own bounds:
/// publishers pre-size for the most, receivers accept any count in range (the encoder's
/// `--keypoints`).
pub use fastreg_network::weights::FEATURE_DIM;
pub use fastreg_network::{MAX_KEYPOINTS, MIN_KEYPOINTS};

/// Whether a feature message of `n` keypoints is in range (what every receiver checks).
pub fn keypoints_in_range(n: usize) -> bool {
    (MIN_KEYPOINTS..=MAX_KEYPOINTS).contains(&n)
}
/// The largest cloud a publisher pre-sizes for (points after voxelisation).
pub const MAX_CLOUD_POINTS: usize = 200_000;

/// Stages a message passed, in order; `Header::stamps_ns[stage]` is CLOCK_MONOTONIC at that point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(usize)]
pub enum Stage {
    /// The sensor sweep was taken (the simulator's frame time, mapped onto the monotonic clock).
    Sensor = 0,
    /// Ingest published the voxelised cloud.
    Ingest = 1,
    /// The encoder received it, and published the features.
    EncoderIn = 2,
    EncoderOut = 3,
    /// The matcher received the features, and published the pair.
    MatcherIn = 4,
    MatcherOut = 5,
    /// Fusion received the pair, and published the poses.
    FusionIn = 6,
    FusionOut = 7,
}

pub const STAGES: usize = 8;
pub const STAGE_NAMES: [&str; STAGES] =
    ["sensor", "ingest", "encoder in", "encoder out", "matcher in", "matcher out", "fusion in", "fusion out"];

/// A rigid transform as the first three rows of its matrix, row-major (m).
pub type Rows = [f64; 12];

pub const IDENTITY: Rows = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];

/// A pose as wire rows.
pub fn rows_of(p: &fastreg_registration::Pose) -> Rows {
    let m = p.to_homogeneous();
    std::array::from_fn(|i| m[(i / 4, i % 4)])
}

/// Wire rows as a pose (the rotation block projected onto the nearest rotation); `None` when the rows
/// are not finite or not close to a rigid transform (nothing from the wire is trusted).
pub fn pose_of(r: &Rows) -> Option<fastreg_registration::Pose> {
    if !r.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().take(3).enumerate() {
        row.copy_from_slice(&r[i * 4..i * 4 + 4]);
    }
    m[3][3] = 1.0;
    let m = nalgebra::Matrix4::from_fn(|i, j| m[i][j]);
    fastreg_registration::transform::from_matrix(&m).ok()
}

/// The header every cloud and feature message carries.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::Header")]
pub struct Header {
    pub layout: u32,
    pub agent: u32,
    /// Frame sequence number of the agent's sensor.
    pub seq: u64,
    pub stamps_ns: [u64; STAGES],
    /// Ground truth `world_from_sensor` when the source knows it (simulator, CODD); `has_gt` says so.
    pub gt_world_from_sensor: Rows,
    pub has_gt: u32,
    pub _reserved: u32,
    /// The sensor's coarse world position from the vehicle's GNSS, as a V2X message carries it
    /// (metres of error, no orientation); `has_gnss` says so. The matcher's schedule uses it to
    /// leave out pairs clearly beyond range; no pose is taken from it.
    pub gnss_world_xyz_m: [f64; 3],
    /// The 1σ error of `gnss_world_xyz_m` along each horizontal axis (m, > 0).
    pub gnss_sigma_m: f32,
    pub has_gnss: u32,
}

impl Default for Header {
    fn default() -> Self {
        Self {
            layout: LAYOUT_VERSION,
            agent: 0,
            seq: 0,
            stamps_ns: [0; STAGES],
            gt_world_from_sensor: IDENTITY,
            has_gt: 0,
            _reserved: 0,
            gnss_world_xyz_m: [0.0; 3],
            gnss_sigma_m: 0.0,
            has_gnss: 0,
        }
    }
}

impl Header {
    /// The GNSS position and its 1σ, when the header carries one.
    pub fn gnss(&self) -> Option<([f64; 3], f64)> {
        (self.has_gnss == 1).then_some((self.gnss_world_xyz_m, self.gnss_sigma_m as f64))
    }
}

/// One point of a cloud, laid out as `fastreg_registration::Point` (x, y, z, intensity; 16 bytes).
#[repr(C)]
#[repr(align(16))]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("fastreg::WirePoint")]
pub struct WirePoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub intensity: f32,
}

/// One keypoint with its features after self attention (not normalised).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::FeatureRow")]
pub struct FeatureRow {
    pub xyz: [f32; 3],
    pub _pad: f32,
    pub f: [f32; FEATURE_DIM],
}

impl Default for FeatureRow {
    fn default() -> Self {
        Self { xyz: [0.0; 3], _pad: 0.0, f: [0.0; FEATURE_DIM] }
    }
}

/// One pairwise registration (matcher → fusion).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::PairMsg")]
pub struct PairMsg {
    pub layout: u32,
    pub source: u32,
    pub target: u32,
    /// RANSAC inliers of a global registration (0 when tracked).
    pub inliers: u32,
    /// A [`Status`] code.
    pub status: u32,
    /// A [`Reason`] code (0 when registered or tracked).
    pub reason: u32,
    pub source_seq: u64,
    pub target_seq: u64,
    pub target_from_source: Rows,
    /// RANSAC inlier fraction over the source keypoints' matches (global registrations).
    pub fitness: f64,
    /// Calibrated probability that this frame's estimate is within 0.6 m / 5° (0 when none was made).
    pub confidence: f64,
    /// The newer of the two clouds' header stamps, with the matcher's stages filled in.
    pub stamps_ns: [u64; STAGES],
    /// Matcher compute time: cross attention + matching + RANSAC (ms).
    pub match_ms: f64,
    /// Ground truth `target_from_source` when both clouds carried one; `has_gt` says so.
    pub gt_target_from_source: Rows,
    pub has_gt: u32,
    pub _reserved: u32,
}

impl Default for PairMsg {
    fn default() -> Self {
        Self {
            layout: LAYOUT_VERSION,
            source: 0,
            target: 0,
            inliers: 0,
            status: Status::Unknown as u32,
            reason: Reason::None as u32,
            source_seq: 0,
            target_seq: 0,
            target_from_source: IDENTITY,
            fitness: 0.0,
            confidence: 0.0,
            stamps_ns: [0; STAGES],
            match_ms: 0.0,
            gt_target_from_source: IDENTITY,
            has_gt: 0,
            _reserved: 0,
        }
    }
}

/// The header of a global registration's RANSAC inliers (matcher → recorder), the slice holding one
/// [`InlierRow`] per inlier.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("fastreg::InlierHeader")]
pub struct InlierHeader {
    pub layout: u32,
    pub source: u32,
    pub target: u32,
    pub _pad: u32,
    pub source_seq: u64,
    pub target_seq: u64,
}

/// One inlier correspondence: a source keypoint and the target keypoint matched to it, each in its
/// sensor frame (m).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("fastreg::InlierRow")]
pub struct InlierRow {
    pub source: [f32; 3],
    pub target: [f32; 3],
}

/// One agent's fused pose in the ego frame (fusion → consumers).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::PoseMsg")]
pub struct PoseMsg {
    pub layout: u32,
    pub ego: u32,
    pub agent: u32,
    /// A [`Status`] code.
    pub status: u32,
    /// A [`Reason`] code (0 when registered or tracked).
    pub reason: u32,
    pub _pad: u32,
    pub seq: u64,
    pub ego_from_agent: Rows,
    /// Diagonal of the 6×6 covariance over (ωx, ωy, ωz, tx, ty, tz).
    pub covariance_diag: [f64; 6],
    pub age_s: f64,
    /// Calibrated probability that the pose is within 0.6 m / 5°.
    pub confidence: f64,
    pub stamps_ns: [u64; STAGES],
}

impl Default for PoseMsg {
    fn default() -> Self {
        Self {
            layout: LAYOUT_VERSION,
            ego: 0,
            agent: 0,
            status: Status::Unknown as u32,
            reason: Reason::None as u32,
            _pad: 0,
            seq: 0,
            ego_from_agent: IDENTITY,
            covariance_diag: [0.0; 6],
            age_s: 0.0,
            confidence: 0.0,
            stamps_ns: [0; STAGES],
        }
    }
}

/// Agents a [`DemandMsg`] names at most.
pub const MAX_DEMAND: usize = 64;

/// The agents whose newest clouds the matcher needs encoded (for global registrations), most
/// valuable first. The encoder follows the newest demand while one is fresh, and encodes every
/// agent when none is (a fleet without a tracking matcher).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::DemandMsg")]
pub struct DemandMsg {
    pub layout: u32,
    pub agents_len: u32,
    pub agents: [u32; MAX_DEMAND],
    /// CLOCK_MONOTONIC when issued.
    pub issued_ns: u64,
}

impl Default for DemandMsg {
    fn default() -> Self {
        Self { layout: LAYOUT_VERSION, agents_len: 0, agents: [0; MAX_DEMAND], issued_ns: 0 }
    }
}

impl DemandMsg {
    /// The named agents, or why the message is malformed.
    pub fn agents(&self) -> Result<&[u32], String> {
        if self.layout != LAYOUT_VERSION {
            return Err(format!("demand layout {} (expected {LAYOUT_VERSION})", self.layout));
        }
        self.agents
            .get(..self.agents_len as usize)
            .ok_or_else(|| format!("demand names {} agents (at most {MAX_DEMAND})", self.agents_len))
    }
}

/// Peers a [`LinkStatusMsg`] describes at most.
pub const MAX_LINK_PEERS: usize = 16;

/// One remote vehicle as the link sees it.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::LinkPeer")]
pub struct LinkPeer {
    /// The vehicle's name (its certificate's common name), NUL-padded UTF-8.
    pub name: [u8; 32],
    /// 1 when a clock estimate exists.
    pub has_clock: u32,
    /// 1 when a message arrived within the link's age bound.
    pub alive: u32,
    /// Estimated `clock_peer − clock_local` (CLOCK_REALTIME, ns) and its bound (half the round trip).
    pub offset_ns: i64,
    pub offset_bound_ns: i64,
    /// Seconds since the last accepted message (−1: never).
    pub last_rx_s: f64,
    /// Feature frames injected into the local bus.
    pub injected: u64,
    /// Arrival latency of the last frame: remote publish to local bus (offset-corrected, ms).
    pub last_latency_ms: f64,
    /// Wire bytes of the last frame.
    pub last_bytes: u64,
}

impl Default for LinkPeer {
    fn default() -> Self {
        Self {
            name: [0; 32],
            has_clock: 0,
            alive: 0,
            offset_ns: 0,
            offset_bound_ns: 0,
            last_rx_s: -1.0,
            injected: 0,
            last_latency_ms: 0.0,
            last_bytes: 0,
        }
    }
}

impl LinkPeer {
    pub fn name_str(&self) -> String {
        let n = self.name.iter().position(|&b| b == 0).unwrap_or(self.name.len());
        String::from_utf8_lossy(&self.name[..n]).into_owned()
    }
}

/// Why the link rejected a message; the index into [`LinkStatusMsg::rejected`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(usize)]
pub enum LinkReject {
    /// Not a configured peer (zenoh's access control stops these first when TLS is on).
    Unknown = 0,
    Malformed = 1,
    Oversized = 2,
    Replayed = 3,
    Stale = 4,
    OutOfOrder = 5,
    /// A configured peer's agent that is not mapped onto a local agent.
    Unmapped = 6,
    /// The key does not name the frame's sender and kind.
    BadKey = 7,
}

pub const LINK_REJECT_KINDS: usize = 8;

impl LinkReject {
    pub const ALL: [Self; LINK_REJECT_KINDS] = [
        Self::Unknown,
        Self::Malformed,
        Self::Oversized,
        Self::Replayed,
        Self::Stale,
        Self::OutOfOrder,
        Self::Unmapped,
        Self::BadKey,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "unknown sender",
            Self::Malformed => "malformed",
            Self::Oversized => "oversized",
            Self::Replayed => "replayed",
            Self::Stale => "stale",
            Self::OutOfOrder => "out of order",
            Self::Unmapped => "unmapped agent",
            Self::BadKey => "bad key",
        }
    }
}

/// The link's state, published once a second.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("fastreg::LinkStatusMsg")]
pub struct LinkStatusMsg {
    pub layout: u32,
    pub peers_len: u32,
    pub peers: [LinkPeer; MAX_LINK_PEERS],
    /// Frames and bytes this vehicle sent.
    pub sent: u64,
    pub sent_bytes: u64,
    /// Rejected messages, indexed by [`LinkReject`].
    pub rejected: [u64; LINK_REJECT_KINDS],
}

impl Default for LinkStatusMsg {
    fn default() -> Self {
        Self {
            layout: LAYOUT_VERSION,
            peers_len: 0,
            peers: [LinkPeer::default(); MAX_LINK_PEERS],
            sent: 0,
            sent_bytes: 0,
            rejected: [0; LINK_REJECT_KINDS],
        }
    }
}

/// `CLOCK_REALTIME` in nanoseconds since the Unix epoch: the clock vehicles share (GNSS/PTP
/// disciplined on a real fleet); the link's wire times use it.
pub fn realtime_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe {
        libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts);
    }
    ts.tv_sec * 1_000_000_000 + ts.tv_nsec
}

/// `CLOCK_MONOTONIC` in nanoseconds: one clock for every process of the host, so stage stamps taken
/// in different processes subtract.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Service names.
pub fn cloud_service(agent: u32) -> String {
    format!("fastreg/agent/{agent}/cloud")
}
pub fn features_service(agent: u32) -> String {
    format!("fastreg/agent/{agent}/features")
}
pub const PAIRS_SERVICE: &str = "fastreg/pairs";
pub const POSES_SERVICE: &str = "fastreg/poses";
pub const LINK_SERVICE: &str = "fastreg/link";
pub const DEMAND_SERVICE: &str = "fastreg/demand";
pub const INLIERS_SERVICE: &str = "fastreg/pairs/inliers";

/// The agent id in an agent service name `fastreg/agent/<id>/<kind>`.
pub fn agent_of(service: &str, kind: &str) -> Option<u32> {
    service.strip_prefix("fastreg/agent/")?.strip_suffix(&format!("/{kind}"))?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_pair_every_agent_with_the_ego_or_everyone_and_parse_by_name() {
        let present = [0, 1, 2, 3];
        assert_eq!(Policy::Ego.pairs(0, &present), vec![(1, 0), (2, 0), (3, 0)]);
        assert_eq!(Policy::Ego.pairs(0, &[1, 2]), Vec::<(u32, u32)>::new());
        assert_eq!(Policy::All.pairs(0, &[0, 1, 2]), vec![(1, 0), (2, 0), (2, 1)]);
        for p in Policy::ALL {
            assert_eq!(p.to_string().parse::<Policy>(), Ok(p));
        }
        assert!("every".parse::<Policy>().is_err_and(|e| e.contains("every")));
    }

    #[test]
    fn every_malformed_message_is_named() {
        let h = Header { agent: 3, ..Default::default() };
        let rows = vec![FeatureRow::default(); MIN_KEYPOINTS];
        assert_eq!(check_features(&h, &rows, 3), Ok(()));
        assert_eq!(check_features(&h, &rows, 4), Err(Malformed::Agent { named: 3, service: 4 }));
        assert_eq!(check_features(&h, &rows[1..], 3), Err(Malformed::Rows(MIN_KEYPOINTS - 1)));
        let mut bad = rows.clone();
        bad[9].f[0] = f32::NAN;
        assert_eq!(check_features(&h, &bad, 3), Err(Malformed::NotFinite { what: "row", index: 9 }));
        let old = Header { layout: LAYOUT_VERSION + 1, ..h };
        assert_eq!(check_features(&old, &rows, 3), Err(Malformed::Layout(LAYOUT_VERSION + 1)));
        let pts = [
            WirePoint { x: 1.0, y: 2.0, z: 3.0, intensity: 0.5 },
            WirePoint { x: f32::INFINITY, ..Default::default() },
        ];
        assert_eq!(check_cloud(&h, &pts[..1], 3), Ok(()));
        assert_eq!(check_cloud(&h, &[], 3), Err(Malformed::Points(0)));
        assert_eq!(check_cloud(&h, &pts, 3), Err(Malformed::NotFinite { what: "point", index: 1 }));
        assert!(Malformed::Rows(1).to_string().contains("1 rows"));
        let located = Header { gnss_world_xyz_m: [10.0, -4.0, 1.8], gnss_sigma_m: 2.0, has_gnss: 1, ..h };
        assert_eq!(check_cloud(&located, &pts[..1], 3), Ok(()));
        assert_eq!(located.gnss(), Some(([10.0, -4.0, 1.8], 2.0)));
        assert_eq!(h.gnss(), None);
        for bad in [
            Header { has_gnss: 2, ..located },
            Header { gnss_world_xyz_m: [f64::NAN, 0.0, 0.0], ..located },
            Header { gnss_sigma_m: 0.0, ..located },
            Header { gnss_sigma_m: f32::INFINITY, ..located },
        ] {
            let e = check_features(&bad, &rows, 3).expect_err("a malformed GNSS position is refused");
            assert!(matches!(e, Malformed::Gnss { .. }) && e.to_string().contains("GNSS"), "{e}");
        }
        // an absent position is not looked at
        assert_eq!(check_cloud(&Header { gnss_sigma_m: f32::NAN, ..h }, &pts[..1], 3), Ok(()));
    }

    #[test]
    fn wire_point_matches_the_registration_point_layout() {
        assert_eq!(std::mem::size_of::<WirePoint>(), 16);
        assert_eq!(std::mem::align_of::<WirePoint>(), 16);
        assert_eq!(std::mem::size_of::<FeatureRow>(), 16 + 4 * FEATURE_DIM);
    }

    #[test]
    fn poses_round_trip_and_garbage_is_refused() {
        let p = fastreg_registration::transform::from_translation_rotvec([1.0, -2.0, 0.5], [0.1, 0.2, -0.3]);
        let q = pose_of(&rows_of(&p)).expect("a rigid transform");
        assert!((q.translation.vector - p.translation.vector).norm() < 1e-12);
        assert!(q.rotation.angle_to(&p.rotation) < 1e-9);
        let mut bad = rows_of(&p);
        bad[5] = f64::NAN;
        assert!(pose_of(&bad).is_none());
    }

    #[test]
    fn link_rejections_index_their_own_counter() {
        for (i, r) in LinkReject::ALL.iter().enumerate() {
            assert_eq!(*r as usize, i, "{r:?}");
        }
    }

    #[test]
    fn status_and_reason_codes_round_trip_and_garbage_is_refused() {
        for s in Status::ALL {
            assert_eq!(Status::try_from(s as u32), Ok(s));
        }
        for r in Reason::ALL {
            assert_eq!(Reason::try_from(r as u32), Ok(r));
        }
        assert_eq!(Status::try_from(9), Err(9));
        assert_eq!(Reason::try_from(77), Err(77));
        let mut d = DemandMsg { agents_len: 2, ..Default::default() };
        d.agents[..2].copy_from_slice(&[3, 0]);
        assert_eq!(d.agents(), Ok(&[3, 0][..]));
        d.agents_len = 65;
        assert!(d.agents().is_err());
    }

    #[test]
    fn names_round_trip() {
        assert_eq!(agent_of(&cloud_service(7), "cloud"), Some(7));
        assert_eq!(agent_of(&features_service(12), "features"), Some(12));
        assert_eq!(agent_of("fastreg/agent/x/cloud", "cloud"), None);
        assert_eq!(agent_of(&cloud_service(7), "features"), None);
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = now_ns();
        let b = now_ns();
        assert!(a > 0 && b >= a);
    }
}
