//! f32 storage that starts on a 64-byte boundary: one cache line, one AVX-512 vector. The dense
//! kernel's weight loads and output stores are whole vectors at multiples of 16 floats from the start,
//! so on an aligned buffer none of them splits across two cache lines (a `Vec<f32>` is only 16-byte
//! aligned by the allocator).

use std::ops::{Deref, DerefMut};

#[repr(C, align(64))]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Line([f32; 16]);

const LINE: usize = 16;

/// A growable f32 buffer on 64-byte boundaries; derefs to `[f32]`.
#[derive(Clone, Default, PartialEq)]
pub struct AlignedF32 {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedF32 {
    /// `len` zeros.
    pub fn zeros(len: usize) -> Self {
        Self { lines: vec![Line::default(); len.div_ceil(LINE)], len }
    }

    /// Values that can be held without reallocating.
    pub fn capacity(&self) -> usize {
        self.lines.capacity() * LINE
    }

    /// Sets the length to `len`; new values (beyond the old length) are zeros, except that values
    /// truncated earlier and still in the buffer's last line may come back (callers write before they
    /// read, as with the scratch pool).
    pub fn resize(&mut self, len: usize) {
        self.lines.resize(len.div_ceil(LINE), Line::default());
        self.len = len;
    }
}

impl Deref for AlignedF32 {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        // SAFETY: `Line` is `repr(C)` around `[f32; 16]` with no padding (64 bytes, align 64), so the
        // lines are `lines.len() · 16 ≥ len` contiguous, initialised f32s.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast::<f32>(), self.len) }
    }
}

impl DerefMut for AlignedF32 {
    fn deref_mut(&mut self) -> &mut [f32] {
        // SAFETY: as in `deref`, with unique access through `&mut self`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<f32>(), self.len) }
    }
}

impl std::fmt::Debug for AlignedF32 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

impl From<&[f32]> for AlignedF32 {
    fn from(v: &[f32]) -> Self {
        let mut a = Self::zeros(v.len());
        a.copy_from_slice(v);
        a
    }
}

#[cfg(test)]
mod tests {
    use super::AlignedF32;

    #[test]
    fn aligned_sized_and_zeroed() {
        for n in [0, 1, 15, 16, 17, 1000] {
            let mut a = AlignedF32::zeros(n);
            assert_eq!(a.len(), n);
            assert!(a.iter().all(|&v| v == 0.0));
            assert_eq!(a.as_ptr() as usize % 64, 0, "{n} values");
            a.resize(n + 40);
            assert_eq!(a.len(), n + 40);
            assert_eq!(a.as_ptr() as usize % 64, 0);
            assert!(a[n..].iter().all(|&v| v == 0.0), "grown values are zeros");
        }
        let v: Vec<f32> = (0..37).map(|i| i as f32).collect();
        let a = AlignedF32::from(&v[..]);
        assert_eq!(&a[..], &v[..]);
        assert_eq!(a.clone().as_ptr() as usize % 64, 0, "a clone is aligned too");
    }
}
