//! Opening the fleet's services the same way in every process (so `open_or_create` never meets a QoS
//! mismatch), discovery by scan, and the per-deployment prefix (`FASTREG_IOX2_PREFIX`).

use core::time::Duration;

pub use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern;
use iceoryx2::waitset::WaitSetRunResult;

use crate::{DemandMsg, FeatureRow, Header, LinkStatusMsg, PairMsg, PoseMsg, WirePoint, agent_of};

pub type Svc = ipc::Service;
pub type CloudService = publish_subscribe::PortFactory<Svc, [WirePoint], Header>;
pub type FeatureService = publish_subscribe::PortFactory<Svc, [FeatureRow], Header>;
pub type PairService = publish_subscribe::PortFactory<Svc, PairMsg, ()>;
pub type PoseService = publish_subscribe::PortFactory<Svc, PoseMsg, ()>;
pub type LinkService = publish_subscribe::PortFactory<Svc, LinkStatusMsg, ()>;
pub type DemandService = publish_subscribe::PortFactory<Svc, DemandMsg, ()>;
pub type EventService = event::PortFactory<Svc>;
pub type InlierService = publish_subscribe::PortFactory<Svc, [crate::InlierRow], crate::InlierHeader>;

/// Event ids on every service's event twin.
pub const EV_DATA: usize = 1;
pub const EV_PUB_CREATED: usize = 10;
pub const EV_PUB_DROPPED: usize = 11;
pub const EV_PUB_DEAD: usize = 12;

/// The environment variable naming a deployment's iceoryx2 prefix: processes with different prefixes
/// never see each other (tests and parallel fleets).
pub const PREFIX_ENV: &str = "FASTREG_IOX2_PREFIX";

/// The deployment's token: the supervisor draws one at random when it starts a fleet and gives it
/// to its processes only, and they join `<prefix><token>_`. A process started by hand with the
/// fleet's prefix (a stray `fastreg matcher`, a stale restart script) lands beside the fleet, not in
/// it, so it can neither take a publisher slot nor publish into it. Observers (`fastreg stats`)
/// read the token from the deployment's token file ([`observe`]).
pub const TOKEN_ENV: &str = "FASTREG_IOX2_TOKEN";

#[derive(Debug, thiserror::Error)]
#[error("{what}: {detail}")]
pub struct IpcError {
    pub what: String,
    pub detail: String,
}

pub type Result<T> = std::result::Result<T, IpcError>;

/// The one conversion of a transport error (iceoryx2's port builders, zenoh's declarations, whose
/// errors are not `std::error::Error`) into an [`IpcError`] naming what failed.
pub trait OrIpc<T> {
    fn or_ipc(self, what: impl Into<String>) -> Result<T>;
}

impl<T, E: std::fmt::Debug> OrIpc<T> for std::result::Result<T, E> {
    fn or_ipc(self, what: impl Into<String>) -> Result<T> {
        self.map_err(|e| {
            let mut detail = format!("{e:?}");
            if detail.contains("ExceedsMaxSupported") {
                detail.push_str(
                    ": every slot of this service is taken (its limits fit the fleet's processes, a recorder and two \
                     `fastreg stats` readers); close a reader, or stop the process of this deployment that holds it",
                );
            }
            IpcError { what: what.into(), detail }
        })
    }
}

/// This process's deployment prefix (`FASTREG_IOX2_PREFIX`, default `fastreg_`), without the token.
pub fn prefix() -> String {
    std::env::var(PREFIX_ENV).unwrap_or_else(|_| "fastreg_".into())
}

/// The iceoryx2 config of this process's deployment: the prefix, and the token when the supervisor
/// gave one ([`TOKEN_ENV`]).
pub fn config() -> Result<Config> {
    deployment(&prefix(), std::env::var(TOKEN_ENV).ok().as_deref())
}

/// The iceoryx2 config of the deployment `prefix` with its `token` (`<prefix><token>_`).
pub fn deployment(prefix: &str, token: Option<&str>) -> Result<Config> {
    match token {
        None => config_with_prefix(prefix),
        Some(t) if !t.is_empty() && t.len() <= 32 && t.bytes().all(|b| b.is_ascii_hexdigit()) => {
            config_with_prefix(&format!("{prefix}{t}_"))
        }
        Some(t) => Err(IpcError { what: TOKEN_ENV.into(), detail: format!("`{t}` is not 1 to 32 hex digits") }),
    }
}

/// A fresh random token (16 hex digits).
pub fn new_token() -> String {
    use std::io::Read;
    let mut b = [0u8; 8];
    let random = std::fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut b)).is_ok();
    if !random {
        // no urandom: the clock and pid still keep two deployments apart
        let x = crate::realtime_ns() as u64 ^ (u64::from(std::process::id()) << 40);
        b = x.to_le_bytes();
    }
    b.iter().map(|v| format!("{v:02x}")).collect()
}

/// The token file of the deployment `prefix` (the owner's alone; removed with the deployment).
pub fn token_file(prefix: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(format!("/dev/shm/{prefix}fleet.token"))
}

/// Writes the deployment's token file, readable by its owner only.
pub fn write_token(prefix: &str, token: &str) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let path = token_file(prefix);
    let _ = std::fs::remove_file(&path);
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(&path)?;
    f.write_all(token.as_bytes())
}

/// The config an observer of the running deployment `prefix` joins: with the token of its token
/// file when a supervisor wrote one, else the bare prefix.
pub fn observe(prefix: &str) -> Result<Config> {
    let token = std::fs::read_to_string(token_file(prefix)).ok().map(|t| t.trim().to_string());
    deployment(prefix, token.as_deref().filter(|t| !t.is_empty()))
}

/// The iceoryx2 config of the deployment named `prefix`.
pub fn config_with_prefix(prefix: &str) -> Result<Config> {
    // the defaults, not `global_config()`: that one looks for config files relative to the working
    // directory and warns on every start when there is none
    let mut c = Config::default();
    c.global.prefix = FileName::new(prefix.as_bytes()).or_ipc(format!("prefix `{prefix}`"))?;
    Ok(c)
}

pub fn node(name: &str, config: &Config) -> Result<Node<Svc>> {
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).or_ipc(format!("node name `{name}`"))?)
        .config(config)
        .create::<Svc>()
        .or_ipc(format!("creating node `{name}`"))?;
    owner_only(&config.global.prefix.to_string());
    // a deployment without a supervisor (systemd units) gets its token file from its first process
    if let Ok(token) = std::env::var(TOKEN_ENV) {
        let p = prefix();
        if !token_file(&p).exists() && config.global.prefix.to_string() == format!("{p}{token}_") {
            let _ = write_token(&p, &token);
        }
    }
    Ok(node)
}

/// iceoryx2 creates the deployment's `global_mgmt` segment writable by every user (0666); the
/// fleet runs as one user, so it is made the owner's alone (0600).
fn owner_only(prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    for e in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
        let name = e.file_name();
        if name.to_string_lossy().starts_with(prefix) && e.metadata().is_ok_and(|m| m.permissions().mode() & 0o077 != 0)
        {
            let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// How many live processes hold a node of the deployment of `config` (a `fastreg stats` of a
/// prefix with none is watching no fleet).
pub fn alive_nodes(config: &Config) -> Result<usize> {
    let mut n = 0;
    Node::<Svc>::list(config, |state| {
        if matches!(state, NodeState::Alive(_)) {
            n += 1;
        }
        CallbackProgression::Continue
    })
    .or_ipc("listing the deployment's nodes")?;
    Ok(n)
}

fn name(s: &str) -> Result<ServiceName> {
    ServiceName::new(s).or_ipc(format!("service name `{s}`"))
}

/// One agent's stream of `[T]` slices with a [`Header`]: one publisher, a few subscribers, the newest
/// frame wins (safe overflow), one frame of history for late joiners.
fn agent_stream<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    node: &Node<Svc>,
    service: &str,
) -> Result<publish_subscribe::PortFactory<Svc, [T], Header>> {
    node.service_builder(&name(service)?)
        .publish_subscribe::<[T]>()
        .user_header::<Header>()
        .max_publishers(1)
        .max_subscribers(8)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .or_ipc(format!("opening {service}"))
}

/// One agent's voxelised clouds.
pub fn cloud_service(node: &Node<Svc>, agent: u32) -> Result<CloudService> {
    agent_stream(node, &crate::cloud_service(agent))
}

/// One agent's encoded features.
pub fn features_service(node: &Node<Svc>, agent: u32) -> Result<FeatureService> {
    agent_stream(node, &crate::features_service(agent))
}

/// Pair estimates: a queue deep enough for every pair of a frame of a large fleet.
pub fn pairs_service(node: &Node<Svc>) -> Result<PairService> {
    node.service_builder(&name(crate::PAIRS_SERVICE)?)
        .publish_subscribe::<PairMsg>()
        .max_publishers(2)
        // fusion, a recorder, the demo's watcher, two `fastreg stats`, one consumer
        .max_subscribers(6)
        .subscriber_max_buffer_size(256)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .or_ipc(format!("opening {}", crate::PAIRS_SERVICE))
}

/// Global registrations' inliers, for recorders and viewers: a short queue (a slow reader loses the
/// oldest, never blocks the matcher).
pub fn inliers_service(node: &Node<Svc>) -> Result<InlierService> {
    node.service_builder(&name(crate::INLIERS_SERVICE)?)
        .publish_subscribe::<[crate::InlierRow]>()
        .user_header::<crate::InlierHeader>()
        .max_publishers(1)
        .max_subscribers(4)
        .subscriber_max_buffer_size(16)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .or_ipc(format!("opening {}", crate::INLIERS_SERVICE))
}

pub fn poses_service(node: &Node<Svc>) -> Result<PoseService> {
    node.service_builder(&name(crate::POSES_SERVICE)?)
        .publish_subscribe::<PoseMsg>()
        .max_publishers(1)
        // a recorder, the demo's watcher, two `fastreg stats`, two consumers
        .max_subscribers(6)
        .subscriber_max_buffer_size(256)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .or_ipc(format!("opening {}", crate::POSES_SERVICE))
}

/// A one-publisher service whose newest message stays in history for a late subscriber.
fn newest_value_service<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<publish_subscribe::PortFactory<Svc, T, ()>> {
    node.service_builder(&name(service)?)
        .publish_subscribe::<T>()
        .max_publishers(1)
        .max_subscribers(4)
        .subscriber_max_buffer_size(4)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .or_ipc(format!("opening {service}"))
}

/// The matcher's demand: the newest one in history for a restarted encoder.
pub fn demand_service(node: &Node<Svc>) -> Result<DemandService> {
    newest_value_service(node, crate::DEMAND_SERVICE)
}

/// The link's status: the newest one in history for a late `fastreg stats`.
pub fn link_service(node: &Node<Svc>) -> Result<LinkService> {
    newest_value_service(node, crate::LINK_SERVICE)
}

/// The event twin of a service (same name, event pattern): data and publisher-lifecycle events.
pub fn event_service(node: &Node<Svc>, service: &str) -> Result<EventService> {
    node.service_builder(&name(service)?)
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .notifier_created_event(EventId::new(EV_PUB_CREATED))
        .notifier_dropped_event(EventId::new(EV_PUB_DROPPED))
        .notifier_dead_event(EventId::new(EV_PUB_DEAD))
        .open_or_create()
        .or_ipc(format!("opening the event service {service}"))
}

/// Agents that currently have a publish-subscribe service of `kind` (`cloud` or `features`): a scan of
/// the deployment's services (iceoryx2 has no creation notification; callers poll on an interval).
pub fn list_agents(config: &Config, kind: &str) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    Svc::list(config, |d| {
        if matches!(d.static_details.messaging_pattern(), MessagingPattern::PublishSubscribe(_))
            && let Some(a) = agent_of(d.static_details.name().as_str(), kind)
        {
            out.push(a);
        }
        CallbackProgression::Continue
    })
    .or_ipc("listing services")?;
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// Waits until one of `listeners` fires or `timeout` passes; `Ok(false)` on SIGINT/SIGTERM.
pub fn wait_any(
    waitset: &WaitSet<Svc>,
    listeners: &[&iceoryx2::port::listener::Listener<Svc>],
    timeout: Duration,
) -> Result<bool> {
    let guards = listeners
        .iter()
        .map(|l| waitset.attach_notification(*l))
        .collect::<std::result::Result<Vec<_>, _>>()
        .or_ipc("attaching a listener")?;
    // an interval keeps the WaitSet valid with no listener attached (no agents yet)
    let tick = waitset.attach_interval(timeout).or_ipc("attaching the interval")?;
    let r = waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout).or_ipc("waiting")?;
    drop(tick);
    drop(guards);
    for l in listeners {
        // drain, or the fd stays readable and the WaitSet spins (notes §7)
        let _ = l.try_wait(|_| {});
    }
    Ok(!matches!(r, WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt))
}

/// Removes what a finished deployment leaves in `/dev/shm` (iceoryx2 keeps one small
/// `<prefix>…global_mgmt` file per prefix forever, notes §7) and its token file. Call only after every process of the
/// deployment has stopped.
pub fn remove_leftovers(prefix: &str) {
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.starts_with(prefix) && (name.ends_with("global_mgmt") || name.ends_with("fleet.token")) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// What a fleet process does as it exits, its node dropped: when no process of the deployment is
/// left alive (the last one out, also when the supervisor was killed and its children stopped on
/// its death), the deployment's last files go too ([`remove_leftovers`]).
pub fn leave() {
    if let Ok(c) = config() {
        tidy(&c, &prefix());
    }
}

/// Removes what dead processes of the deployment (`config`, named `prefix`) left and, when no
/// process of it is alive, its last files: what every process and observer does as it leaves.
pub fn tidy(config: &Config, prefix: &str) {
    remove_dead_nodes(config);
    if alive_nodes(config).is_ok_and(|n| n == 0) {
        remove_leftovers(prefix);
    }
}

/// Removes what processes of the deployment killed with SIGKILL left (their nodes, ports and
/// segments), as iceoryx2 does for a process that creates a node; returns how many nodes.
pub fn remove_dead_nodes(config: &Config) -> usize {
    let mut dead = Vec::new();
    let _ = Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(d) = state {
            dead.push(d);
        }
        CallbackProgression::Continue
    });
    dead.into_iter().filter(|d| d.clone().blocking_remove_stale_resources(Duration::from_millis(500)).is_ok()).count()
}

/// Brings a process's per-agent ports in line with a discovery scan: opens every newly listed agent
/// (runtime join) and drops an agent that has been `silent` (stopped or died; it joins again when it
/// publishes and is listed).
/// Logs joins and departures with the port's `kind` and the member count (a process with ports of
/// several kinds per agent, such as the matcher's clouds and on-demand features, closes each on its
/// own silence).
pub fn sync_members<T, E: std::fmt::Display>(
    kind: &str,
    members: &mut std::collections::BTreeMap<u32, T>,
    listed: &[u32],
    mut open: impl FnMut(u32) -> std::result::Result<T, E>,
    silent: impl Fn(&T) -> bool,
) {
    for &id in listed {
        if let std::collections::btree_map::Entry::Vacant(v) = members.entry(id) {
            match open(id) {
                Ok(p) => {
                    v.insert(p);
                    tracing::info!(agent = id, kind, agents = members.len(), "agent joined");
                }
                Err(e) => tracing::warn!(agent = id, kind, "cannot open agent: {e:#}"),
            }
        }
    }
    let gone: Vec<u32> = members.iter().filter(|(_, p)| silent(p)).map(|(id, _)| *id).collect();
    for id in gone {
        members.remove(&id);
        tracing::info!(agent = id, kind, agents = members.len(), "agent left (its port was silent)");
    }
}

/// Per-agent ports that know when their agent was last heard from.
pub trait Member {
    fn last_seen(&self) -> std::time::Instant;
}

/// A per-agent process's discovery: a scan every `period` ([`rediscover`]), dropping agents silent
/// for longer than `stale`.
#[derive(Debug)]
pub struct Discovery {
    config: Config,
    period: Duration,
    stale: Duration,
    last: Option<std::time::Instant>,
}

impl Discovery {
    pub fn new(config: &Config, period: Duration, stale: Duration) -> Self {
        Self { config: config.clone(), period, stale, last: None }
    }

    /// When a scan is due (the first call, then every `period`): brings `members` in line with the
    /// agents that have a `kind` service.
    pub fn scan<T: Member, E: std::fmt::Display>(
        &mut self,
        kind: &str,
        members: &mut std::collections::BTreeMap<u32, T>,
        open: impl FnMut(u32) -> std::result::Result<T, E>,
    ) -> Result<()> {
        let stale = self.stale;
        rediscover(&self.config, kind, members, open, |p| p.last_seen().elapsed() > stale)
    }

    /// Whether a scan is due now; starts the next period when it is.
    pub fn due(&mut self) -> bool {
        let due = self.last.is_none_or(|t| t.elapsed() >= self.period);
        if due {
            self.last = Some(std::time::Instant::now());
        }
        due
    }
}

/// One discovery step of a per-agent process: scan for agents with a `kind` service and bring
/// `members` in line ([`list_agents`], [`sync_members`]); a port that cannot be opened is logged.
pub fn rediscover<T, E: std::fmt::Display>(
    config: &Config,
    kind: &str,
    members: &mut std::collections::BTreeMap<u32, T>,
    open: impl FnMut(u32) -> std::result::Result<T, E>,
    silent: impl Fn(&T) -> bool,
) -> Result<()> {
    let listed = list_agents(config, kind)?;
    sync_members(kind, members, &listed, open, silent);
    Ok(())
}
