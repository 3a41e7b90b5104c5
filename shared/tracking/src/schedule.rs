//! Which pairs get a global registration (two encodings and a cross attention, tens of
//! milliseconds) at a frame, ordered by value: pairs without a track first, then tracks whose last
//! frame failed or that a global estimate contradicted, then tracks whose last global check is
//! oldest. A pair whose attempts keep failing
//! (no overlap, out of range) backs off exponentially, so it cannot starve the others; while it
//! waits it still takes a slot that no other pair wants, the longest-waiting first, so that a pair
//! coming into range is not left waiting out its backoff with the budget idle.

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
}

impl Default for Schedule {
    fn default() -> Self {
        Self { globals_per_frame: 1, recheck_s: 5.0, retry_s: 0.2, retry_max_s: 3.2, idle_retries: true }
    }
}

impl Schedule {
    /// What a pair wants at sensor time `t`, if anything.
    pub fn want(&self, t: f64, p: &PairTracker) -> Option<Want> {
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
    pub fn pick<'a, K: Copy>(&self, t: f64, pairs: impl IntoIterator<Item = (K, &'a PairTracker)>) -> Vec<(K, Want)> {
        let mut v: Vec<(Want, f64, K)> = pairs
            .into_iter()
            .filter_map(|(k, p)| {
                let w = self.want(t, p)?;
                // within a class, the longest-waiting first
                let since = match w {
                    Want::Acquire | Want::Retry => p.attempts().0.map_or(f64::INFINITY, |l| t - l),
                    _ => p.global_age(t).unwrap_or(f64::INFINITY),
                };
                Some((w, since, k))
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)));
        v.into_iter().take(self.globals_per_frame).map(|(w, _, k)| (k, w)).collect()
    }
}
