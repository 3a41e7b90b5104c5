//! The link between vehicles: publishes this vehicle's agents' encoded features (up to 2048 keypoints ×
//! 128 features, float16 by default) on zenoh, and brings the configured peers' features into the
//! local iceoryx2 bus on `fastreg/agent/<local id>/features`, exactly as the local encoder publishes
//! them, so the matcher and fusion need no change.
//!
//! Keys: `fastreg/link/<vehicle>/features` and `fastreg/link/<vehicle>/hello` (clock exchange).
//! Trust: mutual TLS with the fleet CA, zenoh access control binding each key to the certificate's
//! common name, and in this process: only configured peers and agents, every frame decoded and
//! checked ([`wire`]), fresh ([`gate`], age on the offset-corrected clock [`clock`]), never replayed.
//! Every rejection is counted by reason and shown by `fastreg stats`; the process never exits on
//! network input. Reconnection after a cut or a peer restart is zenoh's (connect endpoints are
//! retried with backoff), and the local fleet runs on meanwhile.

pub mod certs;
pub mod clock;
pub mod config;
pub mod gate;
pub use fastreg_messages::wire;

use fastreg_messages::ipc::OrIpc;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastreg_messages::OrConfig;
use fastreg_messages::ipc::{self, EV_DATA, EventService, FeatureService, Svc};
use fastreg_messages::{
    FEATURE_DIM, FeatureRow, Header, LINK_REJECT_KINDS, LinkPeer, LinkReject, LinkStatusMsg, Stage, now_ns, realtime_ns,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
pub use zenoh;
use zenoh::Wait;

use crate::config::LinkConfig;
use fastreg_messages::wire::{Body, Envelope, Features, Frame, WireError};

/// The largest message zenoh reassembles for the link (bytes); larger ones are dropped by zenoh.
pub const ZENOH_MAX_MESSAGE: usize = 2 << 20;
const _: () = assert!(wire::MAX_FRAME <= ZENOH_MAX_MESSAGE, "a whole frame fits one zenoh message");

/// The root of the link's zenoh keys.
pub const KEY_ROOT: &str = "fastreg/link";

/// The zenoh key of a vehicle's `kind` (`features` or `hello`).
pub fn key(vehicle: &str, kind: &str) -> String {
    format!("{KEY_ROOT}/{vehicle}/{kind}")
}

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Carries agents' features between vehicles over zenoh")]
pub struct Args {
    /// The link's TOML file (`deploy/two-vehicles/*/link.toml`).
    #[arg(long)]
    pub config: std::path::PathBuf,
}

/// Opens the zenoh session a link configuration describes.
pub fn open_session(cfg: &LinkConfig) -> Result<zenoh::Session> {
    let json = cfg.zenoh_json()?;
    let z = zenoh::Config::from_json5(&json).or_ipc("zenoh configuration")?;
    Ok(zenoh::open(z).wait().or_ipc("opening the zenoh session")?)
}

/// What the link knows of one peer.
#[derive(Debug, Default)]
struct Peer {
    features_gate: gate::Gate,
    hello_gate: gate::Gate,
    clock: clock::ClockEstimator,
    /// The peer's last hello: its send time and our receive time (echoed in our hellos).
    last_hello: Option<(i64, i64)>,
    hello_boot: Option<u64>,
    last_rx: Option<Instant>,
    injected: u64,
    last_latency_ms: f64,
    last_bytes: u64,
}

struct Outbound {
    _svc: FeatureService,
    subscriber: Subscriber<Svc, [FeatureRow], Header>,
    _events: EventService,
    listener: Listener<Svc>,
}

struct Inbound {
    _svc: FeatureService,
    publisher: Publisher<Svc, [FeatureRow], Header>,
    _events: EventService,
    notifier: Notifier<Svc>,
}

fn open_outbound(node: &Node<Svc>, agent: u32) -> Result<Outbound> {
    let svc = ipc::features_service(node, agent)?;
    let subscriber = svc.subscriber_builder().create().or_ipc(format!("agent {agent}: features subscriber"))?;
    let events = ipc::event_service(node, &fastreg_messages::features_service(agent))?;
    let listener = events.listener_builder().create().or_ipc(format!("agent {agent}: listener"))?;
    Ok(Outbound { _svc: svc, subscriber, _events: events, listener })
}

fn open_inbound(node: &Node<Svc>, agent: u32) -> Result<Inbound> {
    let svc = ipc::features_service(node, agent)?;
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(fastreg_messages::MAX_KEYPOINTS)
        .max_loaned_samples(1)
        .create()
        .or_ipc(format!("agent {agent}: features publisher (is a local encoder publishing it?)"))?;
    let events = ipc::event_service(node, &fastreg_messages::features_service(agent))?;
    let notifier = events.notifier_builder().create().or_ipc(format!("agent {agent}: notifier"))?;
    Ok(Inbound { _svc: svc, publisher, _events: events, notifier })
}

/// `CLOCK_REALTIME − CLOCK_MONOTONIC` now (ns): maps bus stamps to wire times and back.
fn real_minus_mono() -> i64 {
    realtime_ns() - now_ns() as i64
}

/// The link's state and counters (also what `LinkStatusMsg` reports).
#[derive(Debug)]
pub struct Link {
    cfg: LinkConfig,
    boot: u64,
    seq_features: u64,
    seq_hello: u64,
    peers: BTreeMap<String, Peer>,
    pub sent: u64,
    pub sent_bytes: u64,
    pub rejected: [u64; LINK_REJECT_KINDS],
}

/// What to do with an accepted features frame.
#[derive(Debug)]
pub struct Delivery {
    pub peer: String,
    pub local_agent: u32,
    pub header: Header,
    pub features: Features,
}

impl Link {
    pub fn new(cfg: LinkConfig) -> Self {
        let peers = cfg.peers.iter().map(|p| (p.name.clone(), Peer::default())).collect();
        // a fresh session id per start: the receivers' replay windows are per session
        let boot = fastreg_registration::rng::splitmix64(realtime_ns() as u64 ^ u64::from(std::process::id()) << 32);
        Self {
            cfg,
            boot,
            seq_features: 0,
            seq_hello: 0,
            peers,
            sent: 0,
            sent_bytes: 0,
            rejected: [0; LINK_REJECT_KINDS],
        }
    }

    fn envelope(&self, seq: u64) -> Envelope {
        Envelope { boot: self.boot, seq, sent_ns: realtime_ns(), vehicle: self.cfg.vehicle.clone() }
    }

    /// A local agent's features as a wire frame (bus stamps mapped onto the realtime clock).
    pub fn features_frame(&mut self, h: &Header, rows: &[FeatureRow]) -> Vec<u8> {
        let d = real_minus_mono();
        let st = |s: Stage| {
            let v = h.stamps_ns[s as usize];
            if v == 0 { 0 } else { v as i64 + d }
        };
        self.seq_features += 1;
        let f = Frame {
            envelope: self.envelope(self.seq_features),
            body: Body::Features(Features {
                agent: h.agent,
                frame: h.seq,
                stamps_ns: [st(Stage::Sensor), st(Stage::Ingest), st(Stage::EncoderIn), st(Stage::EncoderOut)],
                gt_world_from_sensor: (h.has_gt == 1).then_some(h.gt_world_from_sensor),
                gnss: (h.has_gnss == 1).then_some((h.gnss_world_xyz_m, h.gnss_sigma_m)),
                xyz: rows.iter().flat_map(|r| r.xyz).collect(),
                features: rows.iter().flat_map(|r| r.f).collect(),
            }),
        };
        let b = wire::encode(&f, self.cfg.precision);
        self.sent += 1;
        self.sent_bytes += b.len() as u64;
        b
    }

    /// This vehicle's hello: for every peer heard from, its last hello's send time and our
    /// receive time.
    pub fn hello_frame(&mut self) -> Vec<u8> {
        let echoes = self
            .peers
            .iter()
            .filter_map(|(n, p)| {
                p.last_hello.map(|(s, r)| wire::Echo { vehicle: n.clone(), peer_sent_ns: s, received_ns: r })
            })
            .collect();
        self.seq_hello += 1;
        let f = Frame { envelope: self.envelope(self.seq_hello), body: Body::Hello(echoes) };
        wire::encode(&f, self.cfg.precision)
    }

    fn reject(&mut self, why: LinkReject, key: &str, detail: &str) {
        let n = &mut self.rejected[why as usize];
        *n += 1;
        if n.is_power_of_two() {
            tracing::warn!(key, count = *n, "rejected ({}): {detail}", why.name());
        }
    }

    /// Checks one message from the network; an accepted features frame comes back as a delivery
    /// for the local bus.
    pub fn receive(&mut self, key: &str, bytes: &[u8]) -> Option<Delivery> {
        let now_real = realtime_ns();
        let mut parts = key.split('/');
        let (Some("fastreg"), Some("link"), Some(name), Some(kind), None) =
            (parts.next(), parts.next(), parts.next(), parts.next(), parts.next())
        else {
            self.reject(LinkReject::BadKey, key, "not fastreg/link/<vehicle>/<kind>");
            return None;
        };
        if name == self.cfg.vehicle {
            return None; // our own publication
        }
        if !self.peers.contains_key(name) {
            self.reject(LinkReject::Unknown, key, "not a configured peer");
            return None;
        }
        let frame = match wire::decode(bytes) {
            Ok(f) => f,
            Err(e @ WireError::Oversized(_)) => {
                self.reject(LinkReject::Oversized, key, &e.to_string());
                return None;
            }
            Err(e) => {
                self.reject(LinkReject::Malformed, key, &e.to_string());
                return None;
            }
        };
        let kind_ok = matches!((&frame.body, kind), (Body::Features(_), "features") | (Body::Hello(_), "hello"));
        if frame.envelope.vehicle != name || !kind_ok {
            self.reject(LinkReject::BadKey, key, &format!("frame of `{}` on another key", frame.envelope.vehicle));
            return None;
        }
        let max_age = (self.cfg.max_age_ms * 1e6) as i64;
        let own = self.cfg.vehicle.clone();
        let peer = self.peers.get_mut(name)?;
        let offset = peer.clock.estimate().map_or(0, |o| o.offset_ns);
        let e = &frame.envelope;
        match frame.body {
            Body::Hello(echoes) => {
                // hellos set the clock, so they are not aged by it; a day bounds garbage
                let v = peer.hello_gate.check(e.boot, e.seq, 0, 86_400_000_000_000, now_real, false);
                if v != gate::Verdict::Accept {
                    let why = if v == gate::Verdict::Replayed { LinkReject::Replayed } else { LinkReject::Stale };
                    self.reject(why, key, &format!("hello {v:?}"));
                    return None;
                }
                if peer.hello_boot != Some(e.boot) {
                    peer.clock.reset(); // a restarted peer: its clock may have been stepped
                    peer.hello_boot = Some(e.boot);
                }
                if let Some(x) = echoes.iter().find(|x| x.vehicle == own) {
                    peer.clock.add(x.peer_sent_ns, x.received_ns, e.sent_ns, now_real);
                }
                peer.last_hello = Some((e.sent_ns, now_real));
                peer.last_rx = Some(Instant::now());
                None
            }
            Body::Features(f) => {
                let age = now_real - (e.sent_ns - offset);
                let v = peer.features_gate.check(e.boot, e.seq, age, max_age, now_real, true);
                let why = match v {
                    gate::Verdict::Accept => None,
                    gate::Verdict::Replayed => Some(LinkReject::Replayed),
                    gate::Verdict::Stale => Some(LinkReject::Stale),
                    gate::Verdict::OutOfOrder => Some(LinkReject::OutOfOrder),
                };
                if let Some(why) = why {
                    self.reject(why, key, &format!("frame {} age {:.1} ms", e.seq, age as f64 * 1e-6));
                    return None;
                }
                // the sweep itself must be fresh too (a frame encoded long ago and sent now is stale)
                let sensor_age = now_real - (f.stamps_ns[0] - offset);
                if f.stamps_ns[0] != 0 && sensor_age > max_age * 4 {
                    self.reject(LinkReject::Stale, key, &format!("sweep {:.0} ms old", sensor_age as f64 * 1e-6));
                    return None;
                }
                let Some(local) = self.cfg.local_agent(name, f.agent) else {
                    self.reject(LinkReject::Unmapped, key, &format!("agent {} is not mapped", f.agent));
                    return None;
                };
                peer.last_rx = Some(Instant::now());
                peer.last_bytes = bytes.len() as u64;
                peer.last_latency_ms = age as f64 * 1e-6;
                peer.injected += 1;
                let d = real_minus_mono();
                let mono = |t: i64| if t == 0 { 0 } else { (t - offset - d).max(1) as u64 };
                let mut h = Header { agent: local, seq: f.frame, ..Default::default() };
                h.stamps_ns[Stage::Sensor as usize] = mono(f.stamps_ns[0]);
                h.stamps_ns[Stage::Ingest as usize] = mono(f.stamps_ns[1]);
                h.stamps_ns[Stage::EncoderIn as usize] = mono(f.stamps_ns[2]);
                h.stamps_ns[Stage::EncoderOut as usize] = mono(f.stamps_ns[3]);
                if let Some(g) = f.gt_world_from_sensor {
                    h.gt_world_from_sensor = g;
                    h.has_gt = 1;
                }
                if let Some((p, s)) = f.gnss {
                    (h.gnss_world_xyz_m, h.gnss_sigma_m, h.has_gnss) = (p, s, 1);
                }
                Some(Delivery { peer: name.to_string(), local_agent: local, header: h, features: f })
            }
        }
    }

    pub fn status(&self) -> LinkStatusMsg {
        let mut m = LinkStatusMsg {
            sent: self.sent,
            sent_bytes: self.sent_bytes,
            rejected: self.rejected,
            ..Default::default()
        };
        for (i, (name, p)) in self.peers.iter().enumerate().take(fastreg_messages::MAX_LINK_PEERS) {
            let mut lp = LinkPeer::default();
            let n = name.as_bytes();
            lp.name[..n.len().min(31)].copy_from_slice(&n[..n.len().min(31)]);
            if let Some(o) = p.clock.estimate() {
                lp.has_clock = 1;
                lp.offset_ns = o.offset_ns;
                lp.offset_bound_ns = o.bound_ns;
            }
            let rx = p.last_rx.map(|t| t.elapsed().as_secs_f64());
            lp.last_rx_s = rx.unwrap_or(-1.0);
            lp.alive = u32::from(rx.is_some_and(|s| s < self.cfg.alive_s));
            lp.injected = p.injected;
            lp.last_latency_ms = p.last_latency_ms;
            lp.last_bytes = p.last_bytes;
            m.peers[i] = lp;
            m.peers_len = i as u32 + 1;
        }
        m
    }
}

/// Where remote agents enter the local bus: one features publisher per mapped agent, opened when
/// its first frame arrives.
pub struct Bus<'a> {
    node: &'a Node<Svc>,
    inbound: BTreeMap<u32, Inbound>,
}

impl std::fmt::Debug for Bus<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus").field("agents", &self.inbound.keys().collect::<Vec<_>>()).finish()
    }
}

impl<'a> Bus<'a> {
    pub fn new(node: &'a Node<Svc>) -> Self {
        Self { node, inbound: BTreeMap::new() }
    }

    /// Publishes an accepted frame on `fastreg/agent/<local>/features`; false (logged) when the
    /// agent's service cannot be opened or the sample not sent.
    pub fn inject(&mut self, d: &Delivery) -> bool {
        let port = match self.inbound.entry(d.local_agent) {
            std::collections::btree_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::btree_map::Entry::Vacant(slot) => match open_inbound(self.node, d.local_agent) {
                Ok(p) => {
                    tracing::info!(peer = %d.peer, agent = d.local_agent, "remote agent joins the local bus");
                    slot.insert(p)
                }
                Err(e) => {
                    tracing::warn!(peer = %d.peer, agent = d.local_agent, "{e:#}");
                    return false;
                }
            },
        };
        let mut out = match port.publisher.loan_slice_uninit(d.features.xyz.len() / 3) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(agent = d.local_agent, "cannot loan a features sample: {e:?}");
                return false;
            }
        };
        *out.user_header_mut() = d.header;
        let f = &d.features;
        let out = out.write_from_fn(|i| {
            let mut r = FeatureRow { xyz: [f.xyz[i * 3], f.xyz[i * 3 + 1], f.xyz[i * 3 + 2]], ..Default::default() };
            r.f.copy_from_slice(&f.features[i * FEATURE_DIM..(i + 1) * FEATURE_DIM]);
            r
        });
        if let Err(e) = out.send() {
            tracing::warn!(agent = d.local_agent, "injecting features failed: {e:?}");
            return false;
        }
        let _ = port.notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
        true
    }
}

pub fn run(a: &Args) -> Result<()> {
    let cfg = LinkConfig::load(&a.config).or_config()?;
    let session = open_session(&cfg)?;
    let v = cfg.vehicle.clone();
    let pub_opts = |k: String| {
        session
            .declare_publisher(k.clone())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .express(true)
            .wait()
            .or_ipc(format!("declaring the publisher {k}"))
    };
    let features_pub = pub_opts(key(&v, "features"))?;
    let hello_pub = pub_opts(key(&v, "hello"))?;
    // a bounded ring: when this process falls behind, the oldest frames go (explicit backpressure)
    let subscriber = session
        .declare_subscriber(format!("{KEY_ROOT}/**"))
        .with(zenoh::handlers::RingChannel::new(64))
        .wait()
        .or_ipc("declaring the subscriber")?;
    let config = ipc::config().or_config()?;
    let node = ipc::node("link", &config)?;
    let status_svc = ipc::link_service(&node)?;
    let status_pub = status_svc.publisher_builder().create().or_ipc("link status")?;
    let mut outbound = BTreeMap::new();
    for &agent in &cfg.export {
        outbound.insert(agent, open_outbound(&node, agent).context("exported agent")?);
    }
    let mut bus = Bus::new(&node);
    let waitset = WaitSetBuilder::new().create::<Svc>().or_ipc("waitset")?;
    let hello_every = Duration::from_millis(cfg.hello_ms.max(50));
    let mut link = Link::new(cfg);
    let (mut last_hello, mut last_status) = (Instant::now() - hello_every, Instant::now());
    tracing::info!(vehicle = %v, session = %session.zid(), "link up");
    loop {
        let listeners: Vec<&Listener<Svc>> = outbound.values().map(|o| &o.listener).collect();
        if !ipc::wait_any(&waitset, &listeners, Duration::from_millis(5))? {
            tracing::info!(sent = link.sent, rejected = ?link.rejected, "termination requested");
            return Ok(());
        }
        for (&agent, o) in &outbound {
            let mut newest = None;
            while let Ok(Some(s)) = o.subscriber.receive() {
                newest = Some(s);
            }
            let Some(s) = newest else { continue };
            if let Err(why) = fastreg_messages::check_features(s.user_header(), s.payload(), agent) {
                tracing::warn!(agent, "not sending malformed local features: {why}");
                continue;
            }
            let bytes = link.features_frame(s.user_header(), s.payload());
            drop(s);
            if let Err(e) = features_pub.put(bytes).wait() {
                tracing::warn!(agent, "publishing features failed: {e}");
            }
        }
        while let Ok(Some(sample)) = subscriber.try_recv() {
            let k = sample.key_expr().as_str().to_string();
            let bytes = sample.payload().to_bytes();
            let Some(d) = link.receive(&k, &bytes) else { continue };
            bus.inject(&d);
        }
        if last_hello.elapsed() >= hello_every {
            last_hello = Instant::now();
            if let Err(e) = hello_pub.put(link.hello_frame()).wait() {
                tracing::warn!("publishing a hello failed: {e}");
            }
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            let _ = status_pub.send_copy(link.status());
        }
    }
}
