//! The stateful fusion pipeline a fusion process runs: per frame, solve the pose graph over that
//! frame's pairwise registrations, then feed each agent's fused pose to its temporal filter; report
//! every agent's pose in the ego frame with covariance, status and age.

use std::collections::BTreeMap;

use nalgebra::Matrix6;

use crate::filter::{AgentFilter, FilterConfig, TrackStatus, Update};
use crate::graph::{Edge, EdgeVerdict, PoseGraph, SolveConfig};
use crate::lie::Pose;

/// One agent's fused state after a frame.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentState {
    pub agent: u32,
    /// `None` while the agent was never registered (unknown, not the origin).
    pub ego_from_agent: Option<Pose>,
    pub covariance: Matrix6<f64>,
    pub status: TrackStatus,
    /// Seconds since the last accepted registration.
    pub age: f64,
}

/// A pairwise registration between agents identified by id.
#[derive(Clone, Debug, PartialEq)]
pub struct PairEstimate {
    pub source: u32,
    pub target: u32,
    pub target_from_source: Pose,
    pub information: Matrix6<f64>,
}

/// What one frame's fusion decided.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameReport {
    pub agents: Vec<AgentState>,
    /// Per input estimate, in order.
    pub verdicts: Vec<EdgeVerdict>,
    /// What each agent's filter did with this frame's graph pose (agents the graph placed).
    pub updates: Vec<(u32, Update)>,
}

#[derive(Clone, Debug)]
pub struct FleetFusion {
    pub ego: u32,
    solve: SolveConfig,
    filter: FilterConfig,
    filters: BTreeMap<u32, AgentFilter>,
    last_time: Option<f64>,
}

impl FleetFusion {
    pub fn new(ego: u32, solve: SolveConfig, filter: FilterConfig) -> Self {
        Self { ego, solve, filter, filters: BTreeMap::new(), last_time: None }
    }

    /// Registers an agent (it is reported as unknown until a registration places it).
    pub fn add_agent(&mut self, id: u32) {
        if id != self.ego {
            self.filters.entry(id).or_insert_with(|| AgentFilter::new(self.filter.clone()));
        }
    }

    /// Forgets an agent that left the fleet.
    pub fn remove_agent(&mut self, id: u32) {
        self.filters.remove(&id);
    }

    /// Fuses one frame at sensor time `t` (s).
    pub fn step(&mut self, t: f64, estimates: &[PairEstimate]) -> FrameReport {
        for e in estimates {
            self.add_agent(e.source);
            self.add_agent(e.target);
        }
        let dt = self.last_time.map_or(0.0, |l| (t - l).max(0.0));
        self.last_time = Some(t);
        for f in self.filters.values_mut() {
            f.predict(dt);
        }
        // index agents: ego first
        let ids: Vec<u32> = std::iter::once(self.ego).chain(self.filters.keys().copied()).collect();
        let index: BTreeMap<u32, usize> = ids.iter().enumerate().map(|(i, &a)| (a, i)).collect();
        let mut g = PoseGraph::new(ids.len(), 0);
        for e in estimates {
            g.edges.push(Edge {
                source: index[&e.source],
                target: index[&e.target],
                target_from_source: e.target_from_source,
                information: e.information,
            });
        }
        let sol = g.solve(&self.solve);
        let mut updates = Vec::new();
        for (k, id) in ids.iter().enumerate().skip(1) {
            if let (Some(p), Some(f)) = (&sol.poses[k], self.filters.get_mut(id)) {
                // a pose fixed only by rejected edges has no information: skip it
                if p.covariance.iter().all(|v| v.is_finite()) && p.covariance.trace() > 0.0 {
                    updates.push((*id, f.update(&p.ego_from_agent, &p.covariance)));
                }
            }
        }
        let mut agents = vec![AgentState {
            agent: self.ego,
            ego_from_agent: Some(Pose::identity()),
            covariance: Matrix6::zeros(),
            status: TrackStatus::Registered,
            age: 0.0,
        }];
        for (id, f) in &self.filters {
            agents.push(AgentState {
                agent: *id,
                ego_from_agent: f.pose(),
                covariance: f.covariance(),
                status: f.status(),
                age: f.age(),
            });
        }
        FrameReport { agents, verdicts: sol.verdicts, updates }
    }
}

/// Concatenates every agent's cloud moved into the ego frame by its fused pose (agents without a pose
/// are left out). Points are `[x, y, z, intensity]`.
pub fn merge_clouds(clouds: &[(u32, Vec<[f32; 4]>)], states: &[AgentState]) -> Vec<[f32; 4]> {
    let mut out = Vec::new();
    for (id, pts) in clouds {
        let Some(p) = states.iter().find(|s| s.agent == *id).and_then(|s| s.ego_from_agent) else { continue };
        let m = p.to_homogeneous();
        for q in pts {
            let (x, y, z) = (f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
            let w = |r: usize| (m[(r, 0)] * x + m[(r, 1)] * y + m[(r, 2)] * z + m[(r, 3)]) as f32;
            out.push([w(0), w(1), w(2), q[3]]);
        }
    }
    out
}
