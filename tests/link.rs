//! Two vehicles, each a fleet on its own iceoryx2 prefix, linked over zenoh (mutual TLS on loopback):
//! the remote vehicle's features are registered against the local ones within the simulator's
//! ground truth; the remote link killed and restarted is recovered without restarting the local
//! one, and the local fleet keeps registering meanwhile; a peer with a certificate of another CA
//! gets nothing in; malformed, oversized, replayed, stale, late, unmapped and mislabelled frames
//! are counted and dropped.

mod common;

use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use fastreg_link::config::LinkConfig;
use fastreg_link::zenoh::Wait;
use fastreg_messages::wire::{self, Body, Envelope, Features, Frame, Precision};
use fastreg_messages::{PairMsg, ipc};

// The tests of this file run one at a time (`common::alone`): each runs two fleets (two encoders
// and a matcher on two cores), and two of them side by side starve each other.

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port()
}

fn write(path: &Path, text: &str) {
    std::fs::write(path, text).expect("write");
}

/// A link configuration: `me` exports `export` (`"1"`, `"1, 3"`) and maps the peer's `remote` agents
/// to the same ids.
fn link_toml(
    me: &str,
    export: &str,
    peer: &str,
    remote: &[u32],
    certs: &Path,
    listen: u16,
    connect: Option<u16>,
) -> String {
    let connect = connect.map(|p| format!("\"tls/127.0.0.1:{p}\"")).unwrap_or_default();
    let agents: Vec<String> = remote.iter().map(|r| format!("{{ remote = {r}, local = {r} }}")).collect();
    format!(
        r#"vehicle = "{me}"
export = [{export}]
max_age_ms = 1500
hello_ms = 300
listen = ["tls/127.0.0.1:{listen}"]
connect = [{connect}]
[tls]
ca = "{c}/ca.pem"
cert = "{c}/{me}.pem"
key = "{c}/{me}.key"
[[peer]]
name = "{peer}"
agents = [{}]
"#,
        agents.join(", "),
        c = certs.display()
    )
}

fn fleet_toml(prefix: &str, ego: Option<u32>, agents: &str, link: &Path) -> String {
    let mut s = format!("prefix = \"{prefix}\"\n");
    if let Some(e) = ego {
        s += &format!(
            "[[process]]\nname = \"matcher\"\nbinary = \"fastreg-matcher\"\nargs = [\"--ego\", \"{e}\", \"--max-skew-ms\", \"100\"]\n"
        );
    }
    s += &format!(
        r#"[[process]]
name = "encoder"
binary = "fastreg-encoder"
start_delay_s = 0.3
[[process]]
name = "link"
binary = "fastreg-link"
args = ["--config", "{}"]
restart = "always"
[[process]]
name = "ingest"
binary = "fastreg-ingest"
args = ["--agents", "{agents}", "--vehicles", "4", "--source", "sim", "--map", "21", "--seed", "3", "--rate-hz", "2", "--frames", "7", "--repeat", "0", "--epoch-unix-s", "0", "--start-delay-s", "0"]
restart = "never"
"#,
        link.display()
    );
    s
}

/// A running `fastreg fleet up`, stopped with SIGINT when dropped (also when the test fails).
struct Fleet(Child);

impl Fleet {
    /// `token`: the deployment's, so that the test's own nodes join it before it starts.
    fn up(file: &Path, logs: &Path, token: &str) -> Self {
        let c = Command::new(common::bin("fastreg"))
            .env(fastreg_messages::ipc::TOKEN_ENV, token)
            .args(["fleet", "up"])
            .arg(file)
            .arg("--logs")
            .arg(logs)
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("fleet up");
        Self(c)
    }

    fn stop(&mut self) -> std::process::ExitStatus {
        // SAFETY: kill(2) on our child: SIGINT is Ctrl-C for the supervisor.
        unsafe {
            libc_kill(self.0.id() as i32, SIGINT);
        }
        self.0.wait().expect("fleet exit")
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            self.stop();
        }
    }
}

/// The pid of a running `fastreg link --config PATH`.
fn link_pid(config: &Path) -> Option<i32> {
    let want = config.display().to_string();
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else { continue };
        let args: Vec<String> = cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        if args.iter().any(|a| a == "link") && args.iter().any(|a| a == &want) {
            return Some(pid);
        }
    }
    None
}

/// TE (m) and RE (°) of an estimate against the ground truth the pair carries.
fn errors(m: &PairMsg) -> (f64, f64) {
    let (e, g) = (&m.target_from_source, &m.gt_target_from_source);
    let te = ((e[3] - g[3]).powi(2) + (e[7] - g[7]).powi(2) + (e[11] - g[11]).powi(2)).sqrt();
    let tr: f64 = (0..3).map(|i| (0..3).map(|k| e[k * 4 + i] * g[k * 4 + i]).sum::<f64>()).sum();
    (te, ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees())
}

fn frame(vehicle: &str, boot: u64, seq: u64, agent: u32, frame_no: u64) -> Frame {
    let now = fastreg_messages::realtime_ns();
    Frame {
        envelope: Envelope { boot, seq, sent_ns: now, vehicle: vehicle.into() },
        body: Body::Features(Features {
            agent,
            frame: frame_no,
            stamps_ns: [now, now, now, now],
            gt_world_from_sensor: None,
            gnss: None,
            xyz: vec![1.0; 512 * 3],
            features: vec![0.1; 512 * wire::DIM],
        }),
    }
}

#[test]
fn two_vehicles_register_across_the_link_and_survive_a_cut_and_bad_peers() {
    let _fleet = common::alone();
    let root = common::temp_dir("link");
    let certs = root.join("certs");
    let rogue = root.join("rogue");
    let out =
        common::run("fastreg", &["link-certs", "--out", &certs.display().to_string(), "--vehicles", "veh-a,veh-b"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = common::run("fastreg", &["link-certs", "--out", &rogue.display().to_string(), "--vehicles", "veh-b"]);
    assert!(out.status.success());
    let (pa, pb) = (free_port(), free_port());
    let (link_a, link_b) = (root.join("link-a.toml"), root.join("link-b.toml"));
    // veh-a connects to veh-b (so it is veh-a's link that must reconnect after the cut)
    write(&link_a, &link_toml("veh-a", "0", "veh-b", &[1], &certs, pa, Some(pb)));
    write(&link_b, &link_toml("veh-b", "1", "veh-a", &[0], &certs, pb, None));
    let pid = std::process::id();
    let (prefix_a, prefix_b) = (format!("lka{pid}_"), format!("lkb{pid}_"));
    // declared before the fleets and nodes, so dropped after them, also when the test fails
    let _leftovers = common::Leftovers(vec![prefix_a.clone(), prefix_b.clone()]);
    let (fleet_a, fleet_b) = (root.join("fleet-a.toml"), root.join("fleet-b.toml"));
    // veh-a has two sensors of its own (0 and 2), veh-b one (1)
    write(&fleet_a, &fleet_toml(&prefix_a, Some(0), "0,2", &link_a));
    write(&fleet_b, &fleet_toml(&prefix_b, None, "1", &link_b));

    let (token_a, token_b) = (ipc::new_token(), ipc::new_token());
    let config = ipc::deployment(&prefix_a, Some(&token_a)).expect("config");
    let node = ipc::node("link_test", &config).expect("node");
    let pairs_svc = ipc::pairs_service(&node).expect("pairs");
    let pairs = pairs_svc.subscriber_builder().create().expect("subscriber");
    let status_svc = ipc::link_service(&node).expect("link status");
    let status = status_svc.subscriber_builder().create().expect("subscriber");
    let remote_svc = ipc::features_service(&node, 1).expect("features");
    let remote = remote_svc.subscriber_builder().create().expect("subscriber");
    // what veh-b's encoder published, on veh-b's bus
    let config_b = ipc::deployment(&prefix_b, Some(&token_b)).expect("config");
    let node_b = ipc::node("link_test_b", &config_b).expect("node");
    let source_svc = ipc::features_service(&node_b, 1).expect("features");
    let source = source_svc.subscriber_builder().create().expect("subscriber");
    type Rows = Vec<([f32; 3], Vec<f32>)>;
    let rows = |p: &[fastreg_messages::FeatureRow]| -> Rows { p.iter().map(|r| (r.xyz, r.f.to_vec())).collect() };
    let mut sent_by_b: std::collections::BTreeMap<u64, Rows> = Default::default();
    let mut arrived_at_a: std::collections::BTreeMap<u64, Rows> = Default::default();

    let mut a = Fleet::up(&fleet_a, &root.join("logs-a"), &token_a);
    let mut b = Fleet::up(&fleet_b, &root.join("logs-b"), &token_b);
    let logs = format!("logs in {}", root.display());
    let mut got: Vec<PairMsg> = Vec::new();
    let mut seqs = Vec::new();
    let mut last_status = None;
    let mut poll = |got: &mut Vec<PairMsg>, seqs: &mut Vec<u64>, last: &mut Option<fastreg_messages::LinkStatusMsg>| {
        while let Ok(Some(s)) = pairs.receive() {
            got.push(*s);
        }
        while let Ok(Some(s)) = remote.receive() {
            seqs.push(s.user_header().seq);
            if arrived_at_a.len() < 20 {
                arrived_at_a.insert(s.user_header().seq, rows(s.payload()));
            }
        }
        while let Ok(Some(s)) = source.receive() {
            if sent_by_b.len() < 40 {
                sent_by_b.insert(s.user_header().seq, rows(s.payload()));
            }
        }
        while let Ok(Some(s)) = status.receive() {
            *last = Some(*s);
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let remote_pairs = |got: &[PairMsg]| got.iter().filter(|m| m.source == 1 && m.target == 0).count();
    let t = Instant::now();
    while remote_pairs(&got) < 3 && t.elapsed() < Duration::from_secs(120) {
        poll(&mut got, &mut seqs, &mut last_status);
    }
    let remote_now: Vec<&PairMsg> = got.iter().filter(|m| m.source == 1 && m.target == 0).collect();
    assert!(remote_now.len() >= 3, "remote agent 1 is registered against local agent 0 ({} pairs); {logs}", got.len());
    assert!(remote_now.iter().all(|m| m.has_gt == 1), "ground truth crosses the link");
    // bad frames from a session holding veh-b's (valid) certificate, and frames from a rogue CA
    let mut cfg_b = LinkConfig::load(&link_b).expect("link b");
    cfg_b.listen.clear();
    cfg_b.connect = vec![format!("tls/127.0.0.1:{pa}")];
    let mut cfg_r = cfg_b.clone();
    if let Some(t) = &mut cfg_r.tls {
        t.ca = rogue.join("ca.pem");
        t.cert = rogue.join("veh-b.pem");
        t.key = rogue.join("veh-b.key");
    }
    let fake = fastreg_link::open_session(&cfg_b).expect("session");
    let rogue_s = fastreg_link::open_session(&cfg_r).expect("rogue session");
    let k = fastreg_link::key("veh-b", "features");
    // wait until veh-a's subscriber is visible to the fake session (TLS, access control, routing)
    let probe = fake.declare_publisher(k.clone()).wait().expect("publisher");
    let t = Instant::now();
    while !probe.matching_status().wait().is_ok_and(|m| m.matching()) && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(probe.matching_status().wait().is_ok_and(|m| m.matching()), "the fake veh-b session reaches veh-a");
    drop(probe);
    // blocking puts: zenoh's default drops a put that meets a congested queue
    let put = |s: &fastreg_link::zenoh::Session, bytes: Vec<u8>| {
        s.put(k.clone(), bytes)
            .congestion_control(fastreg_link::zenoh::qos::CongestionControl::Block)
            .wait()
            .expect("put")
    };
    let good = wire::encode(&frame("veh-b", 77, 1, 1, 999_999), Precision::F16);
    put(&rogue_s, good.clone()); // a valid frame, but no valid certificate: never arrives
    put(&fake, b"garbage".to_vec());
    put(&fake, good[..good.len() / 2].to_vec());
    put(&fake, vec![0u8; wire::MAX_FRAME + 10]);
    let unmapped = wire::encode(&frame("veh-b", 77, 2, 5, 1), Precision::F16);
    put(&fake, unmapped.clone());
    put(&fake, unmapped); // the same bytes again
    put(&fake, wire::encode(&frame("veh-a", 78, 1, 1, 1), Precision::F16)); // veh-a's name on veh-b's key
    // a frame sent 10 s ago (stale), and a late frame of a session that already sent a newer one
    let mut old = frame("veh-b", 79, 1, 5, 1);
    old.envelope.sent_ns -= 10_000_000_000;
    put(&fake, wire::encode(&old, Precision::F16));
    put(&fake, wire::encode(&frame("veh-b", 80, 10, 5, 1), Precision::F16));
    put(&fake, wire::encode(&frame("veh-b", 80, 9, 5, 1), Precision::F16));
    // beyond what zenoh reassembles for the link: dropped by zenoh before the link sees it
    put(&fake, vec![0u8; 2 * fastreg_link::ZENOH_MAX_MESSAGE]);
    let before = last_status.map_or([0; fastreg_messages::LINK_REJECT_KINDS], |s| s.rejected);
    let t = Instant::now();
    let counted = |s: &Option<fastreg_messages::LinkStatusMsg>| {
        s.is_some_and(|s| {
            use fastreg_messages::LinkReject as R;
            let d = |r: R| s.rejected[r as usize] - before[r as usize];
            d(R::Malformed) >= 2
                && d(R::Oversized) >= 1
                && d(R::Replayed) >= 1
                && d(R::Stale) >= 1
                && d(R::OutOfOrder) >= 1
                && d(R::Unmapped) >= 2
                && d(R::BadKey) >= 1
        })
    };
    while !counted(&last_status) && t.elapsed() < Duration::from_secs(10) {
        poll(&mut got, &mut seqs, &mut last_status);
    }
    let st = last_status.expect("link status");
    assert!(counted(&last_status), "rejections by reason {:?} (before {before:?}); {logs}", st.rejected);
    assert!(!seqs.contains(&999_999), "the rogue's frame never reaches the bus");
    let p = &st.peers[0];
    assert_eq!(p.name_str(), "veh-b");
    assert!(p.has_clock == 1 && p.offset_ns.abs() <= p.offset_bound_ns + 2_000_000, "one host, one clock: {p:?}");
    for s in [fake, rogue_s] {
        s.close().wait().expect("close");
    }

    // the cut: veh-b's link hangs, then dies; veh-a's local pair (2 → 0) keeps coming, and after the
    // supervisor restarts veh-b's link, veh-a's link (never restarted) reconnects and remote pairs resume
    let victim = link_pid(&link_b).expect("veh-b's link is running");
    let a_link = link_pid(&link_a).expect("veh-a's link is running");
    let n0 = got.len();
    let last_remote = got.iter().filter(|m| m.source == 1).map(|m| m.source_seq).max().unwrap_or(0);
    // first a hang of 6 s (SIGSTOP): the local pair keeps coming (tracked at the sensor's 2 Hz, or by
    // its global registrations when the looping 7-frame drive has just broken its track); then the
    // death (SIGKILL), whose restart can be so quick that the cut alone leaves no window to count in
    // SAFETY: kill(2) on a process this test started.
    unsafe {
        libc_kill(victim, SIGSTOP);
    }
    let hang = Instant::now();
    while hang.elapsed() < Duration::from_secs(6) {
        poll(&mut got, &mut seqs, &mut last_status);
    }
    let local_during = got[n0..].iter().filter(|m| m.source == 2).count();
    assert!(local_during >= 2, "the local pair keeps coming while veh-b's link hangs ({local_during}); {logs}");
    // SAFETY: as above.
    unsafe {
        libc_kill(victim, SIGKILL);
    }
    let cut = Instant::now();
    let resumed = |got: &[PairMsg]| got[n0..].iter().any(|m| m.source == 1 && m.source_seq > last_remote + 4);
    while !resumed(&got) && cut.elapsed() < Duration::from_secs(60) {
        poll(&mut got, &mut seqs, &mut last_status);
    }
    assert!(resumed(&got), "remote pairs resume after the cut; {logs}");
    assert_eq!(link_pid(&link_a), Some(a_link), "veh-a's link was not restarted");
    assert_ne!(link_pid(&link_b), Some(victim), "veh-b's link was restarted by its supervisor");

    // the remote features on veh-a's bus are veh-b's encoder output, frame for frame, within float16
    let common: Vec<u64> = arrived_at_a.keys().filter(|k| sent_by_b.contains_key(k)).copied().collect();
    assert!(common.len() >= 2, "frames seen on both buses: {common:?}");
    for k in &common {
        for ((xa, fa), (xb, fb)) in arrived_at_a[k].iter().zip(&sent_by_b[k]) {
            for (a, b) in xa.iter().zip(xb).chain(fa.iter().zip(fb)) {
                assert!((a - b).abs() <= b.abs() * 4.9e-4 + 1e-6, "frame {k}: {a} arrived for {b}");
            }
        }
    }
    // and they register against veh-a's own
    let errs: Vec<(f64, f64, u64, u32)> = got
        .iter()
        .filter(|m| {
            m.source == 1
                && m.target == 0
                && fastreg_messages::Status::try_from(m.status).is_ok_and(fastreg_messages::Status::is_reported)
        })
        .map(|m| {
            let (te, re) = errors(m);
            (te, re, m.source_seq % 7, m.inliers)
        })
        .collect();
    eprintln!("remote pairs (TE m, RE °, frame, inliers): {errs:?}");
    assert!(
        errs.iter().filter(|&&(te, re, ..)| te < 0.6 && re < 5.0).count() * 2 >= errs.len(),
        "most remote pairs within 0.6 m / 5° of the ground truth: {errs:?}"
    );

    for f in [&mut a, &mut b] {
        let st = f.stop();
        assert!(st.success(), "supervisor stops cleanly: {st}");
    }
    let _ = std::fs::remove_dir_all(&root);
}

unsafe extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

// Linux signal numbers (signal(7)).
const SIGINT: i32 = 2;
const SIGKILL: i32 = 9;
const SIGSTOP: i32 = 19;

/// A vehicle's fleet for the chaos run: every process restarts (ingest on the shared sensor clock
/// resumes at the current frame). Both vehicles' fleets share this host's cores, where each vehicle
/// has its own computer, so the remote features and the ego's arrive later than on a vehicle: the
/// matcher's global deadline is 1.5 s instead of 0.6 s (on a 2-core host the remote pairs otherwise
/// find no shared instant in time for tens of seconds after a kill).
fn chaos_fleet(prefix: &str, ego: Option<u32>, agents: &str, link: &Path, weights: &Path) -> common::FleetToml {
    let mut f = common::FleetToml::new(prefix, weights);
    if let Some(e) = ego {
        f = f.process("matcher", "fastreg-matcher", &["--ego", &e.to_string(), "--global-deadline-ms", "1500"]);
    }
    let link = link.display().to_string();
    f.process("encoder", "fastreg-encoder", &[])
        .delay(0.3)
        .process("link", "fastreg-link", &["--config", &link])
        .restart("always")
        .process(
            "ingest",
            "fastreg-ingest",
            &[
                "--agents",
                agents,
                "--vehicles",
                "4",
                "--source",
                "sim",
                "--map",
                "21",
                "--seed",
                "3",
                "--rate-hz",
                "2",
                "--frames",
                "60",
                "--repeat",
                "0",
                "--epoch-unix-s",
                "0",
                "--start-delay-s",
                "0",
            ],
        )
}

fn rss_kb(pid: i32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// Chaos across the link: two vehicles (veh-a: the ego's matcher, agents 0 and 2; veh-b: agents 1
/// and 3 over the link), and every `FASTREG_CHAOS_KILL_S` seconds (default 15) a `kill -9` of a
/// process drawn at random from both fleets: encoder, matcher, ingest or link. Each kill is
/// recovered (a remote pair sensed after it arrives), no agent is lost, and nothing of either
/// deployment is left after the stop. `FASTREG_CHAOS_S` sets the length (default 60 s); the table
/// it prints (`-- --nocapture`) is the one in `docs/RESULTS.md`.
#[test]
fn two_vehicles_recover_from_kills_of_any_process_including_the_links() {
    let _fleet = common::alone();
    let secs: f64 = std::env::var("FASTREG_CHAOS_S").ok().and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let every: f64 = std::env::var("FASTREG_CHAOS_KILL_S").ok().and_then(|s| s.parse().ok()).unwrap_or(15.0);
    let root = common::temp_dir("chaos");
    let certs = root.join("certs");
    let out =
        common::run("fastreg", &["link-certs", "--out", &certs.display().to_string(), "--vehicles", "veh-a,veh-b"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (pa, pb) = (free_port(), free_port());
    let (link_a, link_b) = (root.join("link-a.toml"), root.join("link-b.toml"));
    write(&link_a, &link_toml("veh-a", "0", "veh-b", &[1, 3], &certs, pa, Some(pb)));
    write(&link_b, &link_toml("veh-b", "1, 3", "veh-a", &[0], &certs, pb, None));
    let pid = std::process::id();
    let (prefix_a, prefix_b) = (format!("cha{pid}_"), format!("chb{pid}_"));
    let _leftovers = common::Leftovers(vec![prefix_a.clone(), prefix_b.clone()]);
    let weights = fastreg_testkit::shipped_weights();
    let (fleet_a, fleet_b) = (root.join("fleet-a.toml"), root.join("fleet-b.toml"));
    chaos_fleet(&prefix_a, Some(0), "0,2", &link_a, &weights).write(&fleet_a);
    chaos_fleet(&prefix_b, None, "1,3", &link_b, &weights).write(&fleet_b);
    let (token_a, token_b) = (ipc::new_token(), ipc::new_token());
    let config = ipc::deployment(&prefix_a, Some(&token_a)).expect("config");
    let node = ipc::node("chaos_test", &config).expect("node");
    let pairs_svc = ipc::pairs_service(&node).expect("pairs");
    let pairs = pairs_svc.subscriber_builder().create().expect("subscriber");
    // the remote agents' features as they arrive on veh-a's bus (agent 3 may be out of the ego's
    // range, so without pairs)
    let remote_svc: Vec<_> = [1, 3].iter().map(|&r| ipc::features_service(&node, r).expect("features")).collect();
    let remote: Vec<_> = remote_svc.iter().map(|s| s.subscriber_builder().create().expect("subscriber")).collect();
    let mut a = Fleet::up(&fleet_a, &root.join("logs-a"), &token_a);
    let mut b = Fleet::up(&fleet_b, &root.join("logs-b"), &token_b);
    let logs = format!("logs in {}", root.display());
    let mut got: Vec<PairMsg> = Vec::new();
    let mut heard: std::collections::BTreeMap<u32, u64> = Default::default();
    let poll = |got: &mut Vec<PairMsg>, heard: &mut std::collections::BTreeMap<u32, u64>| {
        while let Ok(Some(s)) = pairs.receive() {
            got.push(*s);
        }
        for (r, sub) in [1, 3].iter().zip(&remote) {
            while let Ok(Some(s)) = sub.receive() {
                heard.insert(*r, s.user_header().stamps_ns[fastreg_messages::Stage::Sensor as usize]);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let sensed = |m: &PairMsg| m.stamps_ns[fastreg_messages::Stage::Sensor as usize];
    let remote_after = |got: &[PairMsg], t: u64| got.iter().any(|m| (m.source == 1 || m.source == 3) && sensed(m) > t);
    // warm: remote pairs flow
    let t = Instant::now();
    while !remote_after(&got, 0) && t.elapsed() < Duration::from_secs(120) {
        poll(&mut got, &mut heard);
    }
    assert!(remote_after(&got, 0), "no remote pair before the chaos; {logs}");
    let names = ["encoder", "matcher", "ingest", "link"];
    let pids = |fleet: &Fleet, name: &str| common::children_named(fleet.0.id(), name);
    let rss_of = |a: &Fleet, b: &Fleet| -> Vec<(String, u64)> {
        let mut v = Vec::new();
        for (tag, f) in [("veh-a", a), ("veh-b", b)] {
            for n in names {
                if let Some(&p) = pids(f, n).first()
                    && let Some(kb) = rss_kb(p)
                {
                    v.push((format!("{tag} {n}"), kb));
                }
            }
        }
        v
    };
    let rss_start = rss_of(&a, &b);
    // (process, seconds into the run, seconds to recovery)
    let mut kills: Vec<(String, f64, Option<f64>)> = Vec::new();
    // seeded (`FASTREG_CHAOS_SEED`, default 42: ingest, a link, the matcher in the first kills)
    let seed: u64 = std::env::var("FASTREG_CHAOS_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(42);
    let mut rng = seed.max(1);
    let start = Instant::now();
    let mut next_kill = every;
    while start.elapsed().as_secs_f64() < secs {
        poll(&mut got, &mut heard);
        if start.elapsed().as_secs_f64() < next_kill {
            continue;
        }
        next_kill += every;
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let (tag, fleet) = if rng.is_multiple_of(2) { ("veh-a", &a) } else { ("veh-b", &b) };
        let pool: Vec<&str> = names.iter().copied().filter(|n| tag == "veh-a" || *n != "matcher").collect();
        let name = pool[(rng >> 8) as usize % pool.len()];
        let Some(&victim) = pids(fleet, name).first() else { continue };
        let at = fastreg_messages::now_ns();
        // SAFETY: kill(2) on a process of a fleet this test started.
        unsafe {
            libc_kill(victim, SIGKILL);
        }
        kills.push((format!("{tag} {name}"), start.elapsed().as_secs_f64(), None));
        let k = kills.len() - 1;
        let t = Instant::now();
        while !remote_after(&got, at) && t.elapsed() < Duration::from_secs(40) {
            poll(&mut got, &mut heard);
        }
        // recovery: from the kill to the arrival of the first remote pair sensed after it
        if remote_after(&got, at) {
            kills[k].2 = Some(t.elapsed().as_secs_f64());
        }
    }
    let rss_end = rss_of(&a, &b);
    // no agent lost: the local agent is still registered against the ego, and both remote agents'
    // features still cross the link
    let tail = fastreg_messages::now_ns().saturating_sub(10_000_000_000);
    let t = Instant::now();
    let lost = |got: &[PairMsg], heard: &std::collections::BTreeMap<u32, u64>| -> Vec<u32> {
        let mut v = Vec::new();
        if !got.iter().any(|m| m.source == 2 && sensed(m) > tail) {
            v.push(2);
        }
        v.extend([1, 3].into_iter().filter(|r| heard.get(r).is_none_or(|&s| s <= tail)));
        v
    };
    while !lost(&got, &heard).is_empty() && t.elapsed() < Duration::from_secs(30) {
        poll(&mut got, &mut heard);
    }
    let lost = lost(&got, &heard);
    for f in [&mut a, &mut b] {
        let st = f.stop();
        assert!(st.success(), "supervisor stops cleanly: {st}");
    }
    drop((remote, remote_svc, pairs, pairs_svc, node));
    for (p, t) in [(&prefix_a, &token_a), (&prefix_b, &token_b)] {
        ipc::tidy(&ipc::deployment(p, Some(t)).expect("config"), p);
    }
    let t = Instant::now();
    let mut left = [common::deployment_files(&prefix_a), common::deployment_files(&prefix_b)].concat();
    while !left.is_empty() && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(200));
        left = [common::deployment_files(&prefix_a), common::deployment_files(&prefix_b)].concat();
    }
    println!("two-vehicle chaos: {secs:.0} s, a kill every {every:.0} s, seed {seed}");
    println!("| killed | at (s) | recovery (s) |\n|---|---|---|");
    for (n, at, r) in &kills {
        println!("| {n} | {at:.0} | {} |", r.map_or("not recovered".into(), |r| format!("{r:.2}")));
    }
    println!("resident memory (MB), start → end:");
    for (n, kb) in &rss_start {
        let end =
            rss_end.iter().find(|(m, _)| m == n).map_or("-".into(), |(_, e)| format!("{:.0}", *e as f64 / 1024.0));
        println!("  {n}: {:.0} → {end}", *kb as f64 / 1024.0);
    }
    println!("agents lost: {lost:?}; files left: {}", left.len());
    assert!(!kills.is_empty());
    assert!(kills.iter().all(|k| k.2.is_some()), "every kill recovered: {kills:?}; {logs}");
    assert!(lost.is_empty(), "agents lost: {lost:?}; {logs}");
    assert!(left.is_empty(), "left after the stop: {left:?}");
    let _ = std::fs::remove_dir_all(&root);
}
