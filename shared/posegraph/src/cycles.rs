//! Triangle cycle consistency: for agents a, b, c with edges among all three, the composition of the
//! three relative poses around the loop should be the identity. An edge that lies in no consistent
//! triangle, while some inconsistent triangle of it closes through two edges that are each verified by
//! a consistent triangle, is blamed for that inconsistency.

use std::collections::HashMap;

use crate::graph::Edge;
use crate::lie::{Pose, distance};

/// Loop-closure tolerances for a triangle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CycleTolerance {
    pub translation: f64,
    pub rotation_deg: f64,
}

impl Default for CycleTolerance {
    fn default() -> Self {
        Self { translation: 1.0, rotation_deg: 3.0 }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct CycleReport {
    /// Per edge: (consistent triangles, inconsistent triangles).
    pub counts: Vec<(usize, usize)>,
    /// Edges blamed for an inconsistency.
    pub rejected: Vec<usize>,
}

/// `a_from_b` for the edge set, by agent pair, best (most informative) edge per pair.
fn directed(edges: &[Edge]) -> HashMap<(usize, usize), (usize, Pose)> {
    let mut m: HashMap<(usize, usize), (usize, Pose, f64)> = HashMap::new();
    for (k, e) in edges.iter().enumerate() {
        let w = e.information.trace();
        for (key, pose) in
            [((e.target, e.source), e.target_from_source), ((e.source, e.target), e.target_from_source.inverse())]
        {
            if m.get(&key).is_none_or(|x| w > x.2) {
                m.insert(key, (k, pose, w));
            }
        }
    }
    m.into_iter().map(|(k, v)| (k, (v.0, v.1))).collect()
}

pub fn check(edges: &[Edge], agents: usize, tol: CycleTolerance) -> CycleReport {
    let d = directed(edges);
    let mut counts = vec![(0usize, 0usize); edges.len()];
    let mut bad_triangles = Vec::new();
    for a in 0..agents {
        for b in a + 1..agents {
            for c in b + 1..agents {
                let (Some(ab), Some(bc), Some(ca)) = (d.get(&(a, b)), d.get(&(b, c)), d.get(&(c, a))) else { continue };
                // a_from_b · b_from_c · c_from_a = identity around the loop
                let lp = ab.1 * bc.1 * ca.1;
                let (t, r) = distance(&Pose::identity(), &lp);
                let ok = t < tol.translation && r < tol.rotation_deg;
                for e in [ab.0, bc.0, ca.0] {
                    if ok {
                        counts[e].0 += 1;
                    } else {
                        counts[e].1 += 1;
                    }
                }
                if !ok {
                    bad_triangles.push([ab.0, bc.0, ca.0]);
                }
            }
        }
    }
    let mut rejected: Vec<usize> = (0..edges.len())
        .filter(|&e| {
            counts[e].0 == 0
                && bad_triangles
                    .iter()
                    .any(|t| t.contains(&e) && t.iter().filter(|&&o| o != e).all(|&o| counts[o].0 > 0))
        })
        .collect();
    rejected.sort_unstable();
    CycleReport { counts, rejected }
}
