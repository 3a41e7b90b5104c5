//! Products of two row-major feature matrices (similarities, dot products) through the fused dense
//! kernel.

use rayon::prelude::*;

/// Columns of `b` per packed panel of [`matmul_abt`].
const PANEL: usize = 64;
/// Rows of `a` per task.
const ROWS: usize = 64;

/// `c[m×n] = a[m×k] · b[n×k]ᵀ`, split by rows over the rayon pool. `b` is packed once into column
/// panels of [`PANEL`] (each `k × PANEL`, contiguous), so the kernel's weight loads stay within a few
/// pages however large `n` is (a plain `k × n` transpose strides a whole page per k at n = 2048,
/// and every load missed the TLB).
pub(crate) fn matmul_abt(a: &[f32], m: usize, b: &[f32], n: usize, k: usize, c: &mut [f32]) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(a.len() >= m * k && b.len() >= n * k && c.len() >= m * n, "matmul_abt: {m}×{k} · ({n}×{k})ᵀ");
    let panels = n.div_ceil(PANEL);
    let mut pack = crate::scratch::take(panels * PANEL * k);
    pack.par_chunks_mut(PANEL * k).enumerate().for_each(|(p, panel)| {
        let w = PANEL.min(n - p * PANEL);
        for kk in 0..k {
            for j in 0..w {
                panel[kk * w + j] = b[(p * PANEL + j) * k + kk];
            }
        }
    });
    // SAFETY: f32 → MaybeUninit<f32> is a valid view; the kernel writes only initialised values.
    let c = unsafe { &mut *(&mut c[..m * n] as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]) };
    let level = fastreg_simd::active();
    c.par_chunks_mut(ROWS * n).zip(a[..m * k].par_chunks(ROWS * k)).for_each(|(cc, aa)| {
        let rows = aa.len() / k.max(1);
        for p in 0..panels {
            let w = PANEL.min(n - p * PANEL);
            let panel = &pack[p * PANEL * k..p * PANEL * k + w * k];
            crate::dense::product_at(level, aa, rows, k, panel, w, None, false, &mut cc[p * PANEL..], n);
        }
    });
    crate::scratch::give(pack);
}

#[cfg(test)]
mod tests {
    #[test]
    fn equals_the_plain_product_for_panel_tails() {
        let mut r = fastreg_registration::rng::SplitMix::new(5);
        for (m, n, k) in [(3, 5, 7), (70, 130, 16), (65, 64, 128), (1, 200, 3)] {
            let a: Vec<f32> = (0..m * k).map(|_| r.normal() as f32).collect();
            let b: Vec<f32> = (0..n * k).map(|_| r.normal() as f32).collect();
            let mut c = vec![f32::NAN; m * n];
            super::matmul_abt(&a, m, &b, n, k, &mut c);
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k).map(|q| f64::from(a[i * k + q]) * f64::from(b[j * k + q])).sum();
                    let g = f64::from(c[i * n + j]);
                    assert!((g - want).abs() < 1e-4 * (1.0 + want.abs()), "{m}×{n}×{k} [{i}, {j}]: {g} vs {want}");
                }
            }
        }
    }
}
