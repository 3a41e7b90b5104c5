//! The fleet's codes: what an estimate is ([`Status`]), why it abstained ([`Reason`]), and which
//! pairs the matcher registers ([`Policy`]). Messages carry the first two as `u32`; `TryFrom`
//! refuses any other value.

/// What a pair estimate or a fused pose is. Downstream users filter on this one field: registered
/// and tracked poses passed verification at the calibrated confidence threshold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    /// No pose (never registered, or the track was lost); the pose rows are the identity.
    Unknown = 0,
    /// A global (prior-free) registration that passed verification.
    Registered = 1,
    /// Refined from the track's prediction and verified.
    Tracked = 2,
    /// The track's prediction: this frame's estimate did not pass (see the reason).
    Predicted = 3,
}

impl Status {
    pub const ALL: [Self; 4] = [Self::Unknown, Self::Registered, Self::Tracked, Self::Predicted];
    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Registered => "registered",
            Self::Tracked => "tracked",
            Self::Predicted => "predicted",
        }
    }
    /// Registered or tracked: a pose the fleet vouches for.
    pub fn is_reported(self) -> bool {
        matches!(self, Self::Registered | Self::Tracked)
    }
}

impl TryFrom<u32> for Status {
    type Error = u32;
    fn try_from(v: u32) -> Result<Self, u32> {
        Self::ALL.get(v as usize).copied().ok_or(v)
    }
}

/// Which agent pairs the matcher registers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Policy {
    /// Every agent against the ego.
    #[default]
    Ego,
    /// Every pair (fusion then has cycles and second paths).
    All,
}

impl Policy {
    pub const ALL: [Self; 2] = [Self::Ego, Self::All];
    pub fn name(self) -> &'static str {
        match self {
            Self::Ego => "ego",
            Self::All => "all",
        }
    }

    /// Every (source, target) pair of the agents `present` (ascending ids give ascending pairs):
    /// `(a, ego)` for every other agent, or `(s, t)` for every `s > t`.
    pub fn pairs(self, ego: u32, present: &[u32]) -> Vec<(u32, u32)> {
        match self {
            Self::All => {
                present.iter().flat_map(|&t| present.iter().filter(move |&&s| s > t).map(move |&s| (s, t))).collect()
            }
            Self::Ego if present.contains(&ego) => present.iter().filter(|&&x| x != ego).map(|&x| (x, ego)).collect(),
            Self::Ego => Vec::new(),
        }
    }
}

impl std::fmt::Display for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl TryFrom<&str> for Policy {
    type Error = String;
    fn try_from(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|p| p.name() == s).ok_or_else(|| format!("policy `{s}`: expected ego or all"))
    }
}

impl std::str::FromStr for Policy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::try_from(s)
    }
}

/// Why an estimate is not registered or tracked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Reason {
    None = 0,
    /// RANSAC found fewer consistent matches than a registration needs.
    TooFewInliers = 1,
    /// Verified confidence below the threshold.
    LowConfidence = 2,
    /// A confident global estimate that contradicts a confident track, or a tracked frame whose
    /// odometry and constant-velocity predictions verify at different poses.
    DisagreesWithTrack = 3,
    /// The estimate puts the agents beyond the pair range.
    OutOfRange = 4,
    /// No track yet, and no global registration has been made for this frame.
    NoTrack = 5,
    /// No track, and the agents' GNSS positions put the pair clearly beyond range: no registration
    /// is tried.
    GnssOutOfRange = 6,
}

impl Reason {
    pub const ALL: [Self; 7] = [
        Self::None,
        Self::TooFewInliers,
        Self::LowConfidence,
        Self::DisagreesWithTrack,
        Self::OutOfRange,
        Self::NoTrack,
        Self::GnssOutOfRange,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "",
            Self::TooFewInliers => "too few inliers",
            Self::LowConfidence => "low confidence",
            Self::DisagreesWithTrack => "disagrees with the track",
            Self::OutOfRange => "outside range",
            Self::NoTrack => "no track yet",
            Self::GnssOutOfRange => "outside range by GNSS",
        }
    }

    /// Whether a frame without a pose and with this reason only announces the frame: nothing was
    /// computed for it (no track yet, or no registration tried).
    pub fn announces(self) -> bool {
        matches!(self, Self::NoTrack | Self::GnssOutOfRange)
    }
}

impl TryFrom<u32> for Reason {
    type Error = u32;
    fn try_from(v: u32) -> Result<Self, u32> {
        Self::ALL.get(v as usize).copied().ok_or(v)
    }
}
