//! The matcher's per-agent ports: an agent's clouds (with their odometry and the clouds kept for
//! tracking) and its features.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use fastreg_messages::ipc::{self, CloudService, EventService, FeatureService, OrIpc, Svc};
use fastreg_messages::{FeatureRow, Header, WirePoint};
use fastreg_network::EncodedCloud;
use fastreg_registration::PointCloud;
use fastreg_tracking::cloud::CloudConfig;
use fastreg_tracking::{Odometry, OdometryConfig, TrackCloud};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::{RECENT, sensor_s};

pub(crate) struct CloudPorts {
    pub(crate) _svc: CloudService,
    pub(crate) subscriber: Subscriber<Svc, [WirePoint], Header>,
    pub(crate) _events: EventService,
    pub(crate) listener: Listener<Svc>,
    pub(crate) last_seen: Instant,
    /// The newest clouds, oldest first (a global registration verifies on the clouds of its frame).
    pub(crate) recent: Vec<(Header, Arc<TrackCloud>)>,
    /// The agent's lidar odometry over its clouds: every pair's track predicts from it. It is
    /// stepped only while the agent is in a tracked pair, or from a global registration's frame
    /// when one starts a track ([`CloudPorts::catch_up`]): most of a large fleet's agents are out
    /// of every pair's range, and their odometry would cost the matcher an ICP per agent and frame
    /// for nothing.
    pub(crate) odometry: Odometry,
    /// Clouds received but not yet prepared for tracking: an agent's clouds are prepared when a
    /// pair of it needs them, so that the agents without a track do not delay the tracked poses.
    pub(crate) pending: Vec<(Header, PointCloud)>,
}

impl CloudPorts {
    /// Prepares the pending clouds for tracking, in order, and keeps the newest [`RECENT`].
    pub(crate) fn settle(&mut self, id: u32, cfg: &CloudConfig) {
        for (h, pc) in std::mem::take(&mut self.pending) {
            match TrackCloud::new(&pc, cfg) {
                Ok(tc) => {
                    self.recent.push((h, Arc::new(tc)));
                    if self.recent.len() > RECENT {
                        self.recent.remove(0);
                    }
                }
                Err(e) => tracing::warn!(agent = id, seq = h.seq, "cloud not usable for tracking: {e}"),
            }
        }
    }

    /// Steps the odometry through the held clouds up to the newest, resuming it as
    /// [`fastreg_tracking::Odometry::resume`] says (from frame `from`, a global registration's,
    /// when its chain is idle or older).
    pub(crate) fn catch_up(&mut self, id: u32, cfg: &CloudConfig, from: Option<u64>) {
        self.settle(id, cfg);
        let held: Vec<u64> = self.recent.iter().map(|c| c.0.seq).collect();
        let Some(start) = self.odometry.resume(&held, from) else { return };
        for (h, tc) in self.recent.iter().filter(|c| c.0.seq >= start) {
            let t0 = Instant::now();
            match self.odometry.update(h.seq, sensor_s(h), tc.clone()) {
                Ok(step) => {
                    tracing::debug!(agent = id, seq = h.seq, ms = t0.elapsed().as_secs_f64() * 1e3, ?step, "odometry")
                }
                Err(e) => tracing::warn!(agent = id, seq = h.seq, "odometry failed: {e}"),
            }
        }
    }
}

pub(crate) struct FeaturePorts {
    pub(crate) _svc: FeatureService,
    pub(crate) subscriber: Subscriber<Svc, [FeatureRow], Header>,
    pub(crate) _events: EventService,
    pub(crate) listener: Listener<Svc>,
    pub(crate) last_seen: Instant,
    pub(crate) latest: Option<(Header, Arc<EncodedCloud>)>,
    /// The features received before `latest`, newest first (at most [`FEATURE_HISTORY`]), so that a
    /// pair known only by its features can be registered at an instant both agents were encoded at
    /// when one agent's encoder runs a frame or more behind the other's.
    pub(crate) earlier: std::collections::VecDeque<(Header, Arc<EncodedCloud>)>,
}

/// Features kept per agent besides the latest.
pub(crate) const FEATURE_HISTORY: usize = 4;

impl FeaturePorts {
    /// Makes `f` the latest features, keeping the previous latest among the earlier ones.
    pub(crate) fn push(&mut self, f: (Header, Arc<EncodedCloud>)) {
        if let Some(prev) = self.latest.replace(f) {
            self.earlier.push_front(prev);
            self.earlier.truncate(FEATURE_HISTORY);
        }
    }

    /// Every held features, newest first.
    pub(crate) fn all(&self) -> impl Iterator<Item = &(Header, Arc<EncodedCloud>)> {
        self.latest.iter().chain(self.earlier.iter())
    }

    /// The held features of frame `seq`.
    pub(crate) fn at(&self, seq: u64) -> Option<&(Header, Arc<EncodedCloud>)> {
        self.all().find(|f| f.0.seq == seq)
    }
}

pub(crate) fn open_clouds(node: &Node<Svc>, agent: u32) -> Result<CloudPorts> {
    let svc = ipc::cloud_service(node, agent)?;
    let subscriber = svc.subscriber_builder().create().or_ipc(format!("agent {agent}: cloud subscriber"))?;
    let events = ipc::event_service(node, &fastreg_messages::cloud_service(agent))?;
    let listener = events.listener_builder().create().or_ipc(format!("agent {agent}: listener"))?;
    Ok(CloudPorts {
        _svc: svc,
        subscriber,
        _events: events,
        listener,
        last_seen: Instant::now(),
        recent: Vec::new(),
        odometry: Odometry::new(OdometryConfig::default()),
        pending: Vec::new(),
    })
}

pub(crate) fn open_features(node: &Node<Svc>, agent: u32) -> Result<FeaturePorts> {
    let svc = ipc::features_service(node, agent)?;
    let subscriber =
        svc.subscriber_builder().history_request(1).create().or_ipc(format!("agent {agent}: features subscriber"))?;
    let events = ipc::event_service(node, &fastreg_messages::features_service(agent))?;
    let listener = events.listener_builder().create().or_ipc(format!("agent {agent}: listener"))?;
    Ok(FeaturePorts {
        _svc: svc,
        subscriber,
        _events: events,
        listener,
        last_seen: Instant::now(),
        latest: None,
        earlier: Default::default(),
    })
}

impl ipc::Member for CloudPorts {
    fn last_seen(&self) -> Instant {
        self.last_seen
    }
}

impl ipc::Member for FeaturePorts {
    fn last_seen(&self) -> Instant {
        self.last_seen
    }
}
