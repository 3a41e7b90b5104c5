//! Freshness, order and replay checks for one peer's frames: an age bound on the offset-corrected
//! send time, and per sender session (`boot`) a sliding 64-frame window of seen sequence numbers
//! (the IPsec anti-replay window, RFC 4303 §3.4.3). A session the gate has not seen is accepted only
//! with a fresh frame; at most [`SESSIONS`] are remembered.

/// Sender sessions remembered per peer (a restarting peer, or two links of one vehicle).
pub const SESSIONS: usize = 4;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Accept,
    /// This (session, seq) was accepted before.
    Replayed,
    /// Older than the age bound, or too far in the future.
    Stale,
    /// Newer frames of this session were already accepted (late; the newest wins).
    OutOfOrder,
}

#[derive(Clone, Copy, Debug)]
struct Session {
    boot: u64,
    /// Highest sequence number accepted.
    top: u64,
    /// Bit i: `top − i` was accepted.
    seen: u64,
    /// Local receive time of the last accepted frame (for eviction).
    last_ns: i64,
}

#[derive(Clone, Debug, Default)]
pub struct Gate {
    sessions: Vec<Session>,
}

impl Gate {
    /// `age_ns`: local now − the frame's send time mapped onto the local clock; `max_age_ns` the
    /// bound (a frame from more than `max_age_ns` in the future is stale too: a broken clock).
    /// Only features frames pass the order check (`ordered`); hellos just need to be fresh and new.
    pub fn check(&mut self, boot: u64, seq: u64, age_ns: i64, max_age_ns: i64, now_ns: i64, ordered: bool) -> Verdict {
        let stale = age_ns > max_age_ns || age_ns < -max_age_ns;
        if let Some(s) = self.sessions.iter_mut().find(|s| s.boot == boot) {
            if seq <= s.top {
                let back = s.top - seq;
                if back >= 64 || s.seen & (1 << back) != 0 {
                    return Verdict::Replayed;
                }
                if stale {
                    return Verdict::Stale;
                }
                s.seen |= 1 << back;
                if ordered {
                    return Verdict::OutOfOrder;
                }
            } else {
                if stale {
                    return Verdict::Stale;
                }
                let shift = seq - s.top;
                s.seen = (if shift >= 64 { 0 } else { s.seen << shift }) | 1;
                s.top = seq;
            }
            s.last_ns = now_ns;
            return Verdict::Accept;
        }
        if stale {
            return Verdict::Stale;
        }
        if self.sessions.len() == SESSIONS
            && let Some(oldest) = (0..self.sessions.len()).min_by_key(|&i| self.sessions[i].last_ns)
        {
            self.sessions.swap_remove(oldest);
        }
        self.sessions.push(Session { boot, top: seq, seen: 1, last_ns: now_ns });
        Verdict::Accept
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Verdict::*;

    const MAX: i64 = 500_000_000;

    #[test]
    fn replays_late_frames_and_stale_frames_are_told_apart() {
        let mut g = Gate::default();
        assert_eq!(g.check(1, 10, 0, MAX, 0, true), Accept);
        assert_eq!(g.check(1, 10, 0, MAX, 1, true), Replayed);
        assert_eq!(g.check(1, 12, 0, MAX, 2, true), Accept);
        // 11 arrives after 12: never seen, so not a replay, but late
        assert_eq!(g.check(1, 11, 0, MAX, 3, true), OutOfOrder);
        assert_eq!(g.check(1, 11, 0, MAX, 4, true), Replayed);
        assert_eq!(g.check(1, 13, MAX + 1, MAX, 5, true), Stale);
        assert_eq!(g.check(1, 13, -MAX - 1, MAX, 5, true), Stale);
        // far behind the window: indistinguishable from a replay, refused as one
        assert_eq!(g.check(1, 200, 0, MAX, 6, true), Accept);
        assert_eq!(g.check(1, 100, 0, MAX, 7, true), Replayed);
    }

    #[test]
    fn a_restarted_peer_is_a_new_session_and_old_sessions_stay_guarded() {
        let mut g = Gate::default();
        assert_eq!(g.check(1, 500, 0, MAX, 0, true), Accept);
        // restart: seq starts again at 0 with a new boot id
        assert_eq!(g.check(2, 0, 0, MAX, 1, true), Accept);
        assert_eq!(g.check(2, 1, 0, MAX, 2, true), Accept);
        // a replay of the old session is still caught
        assert_eq!(g.check(1, 500, 0, MAX, 3, true), Replayed);
        // an unknown session must be fresh
        assert_eq!(g.check(3, 0, MAX * 2, MAX, 4, true), Stale);
        for b in 10..20 {
            assert_eq!(g.check(b, 0, 0, MAX, 10 + b as i64, true), Accept);
        }
        assert!(g.sessions.len() <= SESSIONS);
    }
}
