//! Which pairs get a global registration (two encodings and a cross attention, tens of
//! milliseconds) at a frame, ordered by value: pairs without a track first, then tracks whose last
//! frame failed or that a global estimate contradicted, then tracks whose last global check is
//! oldest. A pair whose attempts keep failing
//! (no overlap, out of range) backs off exponentially, so it cannot starve the others; while it
//! waits it still takes a slot that no other pair wants, the longest-waiting first, so that a pair
//! coming into range is not left waiting out its backoff with the budget idle.
//!
//! Where both agents report a coarse GNSS position (what V2X messages carry), a pair without a
//! track that it puts clearly beyond the pair range (its distance less `gnss_sigmas` of the
//! difference's error still beyond `range_m`) is not registered at all, and among pairs of one
//! class the nearest go first: at a fleet's start, and whenever agents drive in and out of range,
//! the compute goes to the pairs that can register. No pose is taken from GNSS.

use crate::pair::PairTracker;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Want {
    /// No track: register from scratch.
    Acquire,
    /// The track's last frame failed verification, or a global estimate contradicted it.
    Rescue,
    /// A routine check of a healthy track.
    Recheck,
    /// No track, and the pair's backoff still runs: only a slot no other pair wants.
    Retry,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    /// Global registrations per frame at most.
    pub globals_per_frame: usize,
    /// A healthy track is checked globally after this long (s).
    pub recheck_s: f64,
    /// A failed acquisition is retried after `retry_s · 2^(failures − 1)`, at most `retry_max_s`.
    pub retry_s: f64,
    pub retry_max_s: f64,
    /// Whether a pair in its backoff takes a slot that no other pair wants ([`Want::Retry`]).
    pub idle_retries: bool,
    /// The pair range (m): the paper's pairs are at most 30 m apart.
    pub range_m: f64,
    /// How many σ of a pair's GNSS distance error a pair must lie beyond `range_m` to be left out
    /// (negative or not finite: GNSS is not used).
    pub gnss_sigmas: f64,
}

impl Default for Schedule {
    fn default() -> Self {
        Self {
            globals_per_frame: 1,
            recheck_s: 5.0,
            retry_s: 0.2,
            retry_max_s: 3.2,
            idle_retries: true,
            range_m: 30.0,
            gnss_sigmas: 3.0,
        }
    }
}

/// How far apart two agents' GNSS positions put them, horizontally, and the 1σ error of that
/// distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Apart {
    pub distance_m: f64,
    pub sigma_m: f64,
}

impl Apart {
    /// From two GNSS positions (world x, y, z) with their per-axis horizontal 1σ: the distance's
    /// error is at most the difference's per-axis σ, √(σa² + σb²), for independent receivers.
    pub fn between(a: ([f64; 3], f64), b: ([f64; 3], f64)) -> Self {
        Self { distance_m: (a.0[0] - b.0[0]).hypot(a.0[1] - b.0[1]), sigma_m: a.1.hypot(b.1) }
    }
}

impl Schedule {
    /// Whether GNSS puts a pair clearly beyond the pair range.
    pub fn beyond_range(&self, apart: Option<Apart>) -> bool {
        self.uses_gnss() && apart.is_some_and(|a| a.distance_m - self.gnss_sigmas * a.sigma_m > self.range_m)
    }

    /// Whether GNSS positions count at all (`gnss_sigmas` non-negative and finite).
    fn uses_gnss(&self) -> bool {
        self.gnss_sigmas >= 0.0 && self.gnss_sigmas.is_finite()
    }

    /// What a pair wants at sensor time `t`, if anything; `apart` is where GNSS puts it, when both
    /// agents report a position.
    pub fn want(&self, t: f64, p: &PairTracker, apart: Option<Apart>) -> Option<Want> {
        if !p.is_tracking() && self.beyond_range(apart) {
            return None;
        }
        if p.is_tracking() {
            if p.misses() > 0 || p.in_doubt() {
                return Some(Want::Rescue);
            }
            return p.global_age(t).is_none_or(|a| a >= self.recheck_s).then_some(Want::Recheck);
        }
        let (last, failures) = p.attempts();
        let wait =
            if failures == 0 { 0.0 } else { (self.retry_s * 2f64.powi(failures as i32 - 1)).min(self.retry_max_s) };
        if last.is_none_or(|l| t - l >= wait - 1e-6) {
            Some(Want::Acquire)
        } else {
            self.idle_retries.then_some(Want::Retry)
        }
    }

    /// The pairs to register globally at `t`, most valuable first, within the budget.
    pub fn pick<'a, K: Copy>(
        &self,
        t: f64,
        pairs: impl IntoIterator<Item = (K, &'a PairTracker, Option<Apart>)>,
    ) -> Vec<(K, Want)> {
        let mut v: Vec<(Want, f64, f64, K)> = pairs
            .into_iter()
            .filter_map(|(k, p, apart)| {
                let w = self.want(t, p, apart)?;
                // within a class, the longest-waiting first
                let since = match w {
                    Want::Acquire | Want::Retry => p.attempts().0.map_or(f64::INFINITY, |l| t - l),
                    _ => p.global_age(t).unwrap_or(f64::INFINITY),
                };
                // then the nearest by GNSS (pairs without a position last)
                let near = apart.filter(|_| self.uses_gnss()).map_or(f64::INFINITY, |a| a.distance_m);
                Some((w, since, near, k))
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)).then(a.2.total_cmp(&b.2)));
        v.into_iter().take(self.globals_per_frame).map(|(w, _, _, k)| (k, w)).collect()
    }
}
