//! Running a computation inside the rayon pool, with its workers kept awake.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long a kept-awake worker goes on polling with nothing to run before it returns to rayon's
/// own idle loop (which yields a few dozen times, then sleeps).
const IDLE_LIMIT: Duration = Duration::from_millis(2);

/// Runs `op` on a worker of the global rayon pool (directly if this thread already is one), and for
/// the duration of the call keeps the other workers polling for work instead of asleep.
///
/// Two costs of short parallel loops on this VM (RESULTS, issue 3): a loop started from a thread
/// outside the pool injects its job and sleeps until a worker has run it, a wake-up each way; and
/// a worker idle for a few dozen polling rounds sleeps, and waking it takes 0.3-1 ms (measured:
/// of a `join` of two 0.9 ms halves, the second half often ran after the first, on the same thread).
/// RANSAC's rounds and the network's layers are many loops of well under a millisecond.
///
/// A polling worker runs whatever the pool has (`rayon::yield_now`) and stops when `op` returns, or
/// after 2 ms (`IDLE_LIMIT`) without work, so that concurrent callers, each holding a worker in a poll,
/// cannot wait on each other for longer than that.
///
/// The polling takes a core from threads outside the pool: the trainer, whose batch loader runs on
/// its own thread, measured slower with its step inside `in_pool` (RESULTS), and does not use it.
pub fn in_pool<R: Send>(op: impl FnOnce() -> R + Send) -> R {
    let threads = rayon::current_num_threads();
    if rayon::current_thread_index().is_some() || threads < 2 {
        return rayon::scope(|_| op());
    }
    let done = AtomicBool::new(false);
    rayon::scope(|s| {
        for _ in 1..threads {
            s.spawn(|_| {
                let mut idle_since = Instant::now();
                let mut idle_polls = 0u32;
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() == Some(rayon::Yield::Executed) {
                        idle_polls = 0;
                        continue;
                    }
                    if idle_polls == 0 {
                        idle_since = Instant::now();
                    }
                    idle_polls += 1;
                    // the clock only every 64 polls: it is a vDSO call
                    if idle_polls.is_multiple_of(64) && idle_since.elapsed() > IDLE_LIMIT {
                        break;
                    }
                    // a few pauses between polls leave the core's issue slots to the other thread
                    for _ in 0..16 {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        let r = op();
        done.store(true, Ordering::Release);
        r
    })
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    #[test]
    fn runs_in_the_pool_and_returns_the_result() {
        let r = super::in_pool(|| (rayon::current_thread_index().is_some(), (0..1000u64).into_par_iter().sum::<u64>()));
        assert_eq!(r, (true, 499_500));
    }

    #[test]
    fn concurrent_callers_all_finish() {
        // callers from outside the pool, each holding a polling worker, must not wait on each other
        let handles: Vec<_> = (0..4u64)
            .map(|k| {
                std::thread::spawn(move || {
                    let sums: Vec<u64> = (0..20)
                        .map(|_| super::in_pool(|| (0..10_000u64).into_par_iter().map(|i| i * k).sum::<u64>()))
                        .collect();
                    sums.iter().all(|&s| s == k * 49_995_000)
                })
            })
            .collect();
        for (k, h) in handles.into_iter().enumerate() {
            assert!(h.join().expect("caller"), "caller {k} got a wrong sum");
        }
    }
}
