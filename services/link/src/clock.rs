//! Clock offset between two vehicles from hello exchanges, NTP-style (RFC 5905 §8): with t1 the
//! peer's send time of its hello, t2 our receive time of it, t3 our send time of the reply and t4
//! the peer's receive time (each on its sender's clock),
//! θ = ((t2 − t1) + (t3 − t4)) / 2 is `clock_replier − clock_asker` and δ = (t4 − t1) − (t3 − t2) the
//! round trip; the true offset lies within θ ± δ/2 whatever the asymmetry. Of the recent samples the
//! one with the smallest δ is kept (the least queueing, the tightest bound).

use std::collections::VecDeque;

/// Samples kept (at 2 Hz hellos, the last 16 s).
pub const WINDOW: usize = 32;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Offset {
    /// `clock_peer − clock_local` (ns).
    pub offset_ns: i64,
    /// |true offset − offset_ns| ≤ bound_ns (half the round trip).
    pub bound_ns: i64,
}

#[derive(Clone, Debug, Default)]
pub struct ClockEstimator {
    samples: VecDeque<Offset>,
}

impl ClockEstimator {
    /// One exchange as seen by us (the asker): `t1` our hello's send time, `t2` the peer's receive
    /// time of it, `t3` the peer's reply send time, `t4` our receive time. Samples with a negative
    /// round trip (clock steps, garbage) are ignored; returns whether it was used.
    pub fn add(&mut self, t1: i64, t2: i64, t3: i64, t4: i64) -> bool {
        let (Some(d41), Some(d32)) = (t4.checked_sub(t1), t3.checked_sub(t2)) else { return false };
        let Some(delta) = d41.checked_sub(d32) else { return false };
        if delta < 0 || d41 < 0 {
            return false;
        }
        let (Some(a), Some(b)) = (t2.checked_sub(t1), t3.checked_sub(t4)) else { return false };
        let theta = ((a as i128 + b as i128) / 2) as i64;
        if self.samples.len() == WINDOW {
            self.samples.pop_front();
        }
        self.samples.push_back(Offset { offset_ns: theta, bound_ns: delta / 2 });
        true
    }

    pub fn estimate(&self) -> Option<Offset> {
        self.samples.iter().min_by_key(|s| s.bound_ns).copied()
    }

    /// Forget (the peer restarted: its clock may have been stepped).
    pub fn reset(&mut self) {
        self.samples.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_known_offset_within_the_bound_under_asymmetric_delays() {
        let true_offset: i64 = 3_250_000_000; // the peer's clock is 3.25 s ahead
        let mut c = ClockEstimator::default();
        let mut rng = fastreg_registration::rng::SplitMix::new(5);
        for k in 0..40i64 {
            let t1 = 1_000_000_000 * k;
            let up = 200_000 + (rng.unit() * 5e6) as i64; // 0.2-5.2 ms there
            let hold = (rng.unit() * 3e8) as i64; // reply up to 300 ms later
            let down = 200_000 + (rng.unit() * 20e6) as i64; // 0.2-20 ms back
            let t2 = t1 + up + true_offset;
            let t3 = t2 + hold;
            let t4 = t3 - true_offset + down;
            assert!(c.add(t1, t2, t3, t4));
        }
        let e = c.estimate().expect("estimate");
        assert!((e.offset_ns - true_offset).abs() <= e.bound_ns, "{e:?}");
        assert!(e.bound_ns < 3_000_000, "the best of 32 samples is tight: {e:?}");
        // a negative round trip (a clock step mid-exchange) is not a sample
        assert!(!c.add(0, 10, 20, 5));
        c.reset();
        assert_eq!(c.estimate(), None);
    }
}
