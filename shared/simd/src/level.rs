//! The one CPU-feature decision: which vector unit the kernels run on, detected once per process and
//! overridable with `FASTREG_SIMD=avx512|avx2|neon|scalar` (capped at what the CPU supports).

use std::sync::OnceLock;

/// A vector instruction set the kernels are compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Level {
    /// Portable code, one lane (every CPU).
    Scalar,
    /// x86-64 AVX2 + FMA, 8 lanes.
    Avx2,
    /// x86-64 AVX-512 (F, DQ, VL, BW), 16 lanes.
    Avx512,
    /// aarch64 Advanced SIMD, 4 lanes.
    Neon,
}

/// The environment variable that overrides the detected level.
pub const ENV: &str = "FASTREG_SIMD";

/// An unknown level name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnknownLevel(pub String);

impl std::fmt::Display for UnknownLevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "unknown SIMD level {:?} (expected avx512, avx2, neon or scalar)", self.0)
    }
}

impl std::error::Error for UnknownLevel {}

impl Level {
    /// Every level, widest first.
    pub const ALL: [Level; 4] = [Level::Avx512, Level::Avx2, Level::Neon, Level::Scalar];

    /// The name `FASTREG_SIMD` takes.
    pub fn name(self) -> &'static str {
        match self {
            Level::Scalar => "scalar",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
            Level::Neon => "neon",
        }
    }

    /// f32 lanes per vector.
    pub fn lanes(self) -> usize {
        match self {
            Level::Scalar => 1,
            Level::Avx2 => 8,
            Level::Avx512 => 16,
            Level::Neon => 4,
        }
    }

    /// Whether this CPU can run the level.
    pub fn supported(self) -> bool {
        match self {
            Level::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => {
                Level::Avx2.supported()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
            }
            #[cfg(target_arch = "aarch64")]
            Level::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The widest level at or below `self` that this CPU runs (AVX-512 falls to AVX2, then to
    /// scalar; NEON to scalar).
    pub fn capped(self) -> Level {
        match self {
            l if l.supported() => l,
            Level::Avx512 => Level::Avx2.capped(),
            _ => Level::Scalar,
        }
    }
}

impl std::str::FromStr for Level {
    type Err = UnknownLevel;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Level::ALL.into_iter().find(|l| l.name().eq_ignore_ascii_case(s.trim())).ok_or_else(|| UnknownLevel(s.into()))
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The widest level this CPU runs.
pub fn detected() -> Level {
    static D: OnceLock<Level> = OnceLock::new();
    *D.get_or_init(|| Level::ALL.into_iter().find(|l| l.supported()).unwrap_or(Level::Scalar))
}

/// Every level this CPU runs, widest first (what the equivalence tests iterate).
pub fn available() -> Vec<Level> {
    Level::ALL.into_iter().filter(|l| l.supported()).collect()
}

/// How the active level was chosen.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Selection {
    /// The level the kernels run on.
    pub active: Level,
    /// The widest level the CPU has.
    pub detected: Level,
    /// `FASTREG_SIMD` as set, if it was.
    pub requested: Option<String>,
    /// Set when `FASTREG_SIMD` named no level (the detected one is used).
    pub error: Option<UnknownLevel>,
}

impl Selection {
    /// Whether the request was lowered to what the CPU supports.
    pub fn capped(&self) -> bool {
        self.requested.as_deref().and_then(|r| r.parse::<Level>().ok()).is_some_and(|r| r != self.active)
    }
}

/// The selection, made once per process from `FASTREG_SIMD` and the CPU.
pub fn selection() -> &'static Selection {
    static S: OnceLock<Selection> = OnceLock::new();
    S.get_or_init(|| {
        let requested = std::env::var(ENV).ok().filter(|v| !v.trim().is_empty());
        let parsed = requested.as_deref().map(str::parse::<Level>);
        let (active, error) = match parsed {
            Some(Ok(l)) => (l.capped(), None),
            Some(Err(e)) => (detected(), Some(e)),
            None => (detected(), None),
        };
        Selection { active, detected: detected(), requested, error }
    })
}

/// The level every dispatched kernel runs on.
#[inline]
pub fn active() -> Level {
    selection().active
}

/// `Err` when `FASTREG_SIMD` is set to a name that is no level (binaries call this at start, so a
/// typo is refused instead of silently running the detected level).
pub fn check_env() -> Result<Level, UnknownLevel> {
    let s = selection();
    match &s.error {
        Some(e) => Err(e.clone()),
        None => Ok(s.active),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for l in Level::ALL {
            assert_eq!(l.name().parse::<Level>(), Ok(l));
            assert_eq!(l.name().to_uppercase().parse::<Level>(), Ok(l));
        }
        let e = "sse9".parse::<Level>().expect_err("no such level");
        assert!(e.to_string().contains("sse9"), "{e}");
    }

    #[test]
    fn capping_never_yields_an_unsupported_level() {
        for l in Level::ALL {
            let c = l.capped();
            assert!(c.supported(), "{l} capped to {c}");
            if l.supported() {
                assert_eq!(c, l);
            }
        }
        assert!(Level::Scalar.supported());
        assert_eq!(available().first().copied(), Some(detected()));
    }
}
