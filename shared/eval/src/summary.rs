//! Table II from per-pair records.

use serde::Serialize;

use crate::{Method, Record};

/// The overlap buckets of Table II (strict lower bounds).
pub const BUCKETS: [f64; 4] = [0.6, 0.5, 0.4, 0.0];

/// One row of the summary table.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub method: Method,
    pub overlap_above: f64,
    pub pairs: usize,
    pub mte_m: f64,
    pub std_te_m: f64,
    pub mre_deg: f64,
    pub std_re_deg: f64,
    pub recall: f64,
    pub time_ms: f64,
    pub std_time_ms: f64,
}

/// Mean and population standard deviation (NaN for none).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt())
}

/// Per method and bucket: mean ± std of TE and RE over every pair (failures included), recall, and
/// time mean ± std.
pub fn summarise(records: &[Record], methods: &[Method]) -> Vec<Summary> {
    let mut out = Vec::new();
    for m in methods {
        for &b in &BUCKETS {
            let rs: Vec<&Record> = records.iter().filter(|r| &r.method == m && r.overlap > b).collect();
            let col = |f: fn(&Record) -> f64| -> Vec<f64> { rs.iter().map(|r| f(r)).collect() };
            let (mte, ste) = mean_std(&col(|r| r.te_m));
            let (mre, sre) = mean_std(&col(|r| r.re_deg));
            let (mt, st) = mean_std(&col(|r| r.total_ms));
            let ok = rs.iter().filter(|r| r.success).count();
            out.push(Summary {
                method: *m,
                overlap_above: b,
                pairs: rs.len(),
                mte_m: mte,
                std_te_m: ste,
                mre_deg: mre,
                std_re_deg: sre,
                recall: if rs.is_empty() { f64::NAN } else { ok as f64 / rs.len() as f64 },
                time_ms: mt,
                std_time_ms: st,
            });
        }
    }
    out
}
