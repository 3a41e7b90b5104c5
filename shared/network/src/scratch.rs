//! Reused f32 buffers for per-call intermediates that do not escape (the gate's factors, per-node
//! products, similarity matrices). A fresh allocation of a megabyte or more comes back from the kernel
//! as zeroed pages, one fault per 4 KiB; on this VM that cost as much as the arithmetic that fills the
//! buffer (the gate's factors: 0.4 ms of page faults for 0.1 ms of work, RESULTS issue 3). The
//! buffers are 64-byte aligned (`AlignedF32`), as the dense kernel's operands want.

use std::cell::RefCell;

use crate::aligned::AlignedF32;

/// Buffers kept per thread.
const KEEP: usize = 12;

thread_local! {
    static POOL: RefCell<Vec<AlignedF32>> = const { RefCell::new(Vec::new()) };
}

/// A buffer of `len` values from this thread's pool (or a new one). Its contents are unspecified
/// (old values, or zeros where it grew): callers write every element before reading it. Hand it back
/// with [`give`].
pub(crate) fn take(len: usize) -> AlignedF32 {
    let v = POOL.with_borrow_mut(|p| {
        // the smallest buffer that fits, else the largest (it then grows once)
        let fit = p.iter().enumerate().filter(|(_, v)| v.capacity() >= len).min_by_key(|(_, v)| v.capacity());
        let i = fit.map(|(i, _)| i).or_else(|| (0..p.len()).max_by_key(|&i| p[i].capacity()));
        i.map(|i| p.swap_remove(i))
    });
    let mut v = v.unwrap_or_default();
    v.resize(len);
    v
}

/// Returns a buffer to this thread's pool.
pub(crate) fn give(v: AlignedF32) {
    POOL.with_borrow_mut(|p| {
        if p.len() < KEEP {
            p.push(v);
        }
    });
}

#[cfg(test)]
mod tests {
    #[test]
    fn buffers_come_back_sized_and_reused() {
        let mut a = super::take(1000);
        assert_eq!(a.len(), 1000);
        a[999] = 7.0;
        let ptr = a.as_ptr();
        super::give(a);
        let b = super::take(500);
        assert_eq!((b.len(), b.as_ptr()), (500, ptr), "the kept buffer is reused");
        assert_eq!(b.as_ptr() as usize % 64, 0, "64-byte aligned");
        let c = super::take(2000);
        assert_eq!(c.len(), 2000);
        super::give(b);
        super::give(c);
    }
}
