//! Cross-process tests of the fleet: real ingest, encoder, matcher and fusion processes over
//! iceoryx2, each test in its own deployment prefix.

mod common;

use common::run;

/// The demo as shipped (5 Hz, the default density), shortened: agent 3 joins at frame 5, agent 2
/// leaves at frame 14.
fn demo(extra: &[&str]) -> String {
    let base = ["demo", "--pairs", "--frames", "20", "--late-frame", "5", "--leave-frame", "14", "--drain-s", "3"];
    let out = run("fastreg", &[&base[..], extra].concat());
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    text
}

/// One row of the demo's pair table.
#[derive(Debug)]
struct Row {
    /// The target's (ego's) frame, and the source's (the same unless the estimate pairs two frames).
    frame: u64,
    source_frame: u64,
    source: u32,
    target: u32,
    distance_m: f64,
    /// Under ground truth (`None` when the demo no longer held both clouds).
    overlap: Option<f64>,
    status: String,
    ok: bool,
}

impl Row {
    fn reported(&self) -> bool {
        self.status == "registered" || self.status == "tracked"
    }
}

/// Rows of the demo's pair table, every status included.
fn pairs(text: &str) -> Vec<Row> {
    text.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let (s, t) = f.get(1)?.split_once('→')?;
            let (frame, source_frame) = match f[0].split_once(':') {
                Some((t, s)) => (t.parse().ok()?, s.parse().ok()?),
                None => (f[0].parse().ok()?, f[0].parse().ok()?),
            };
            Some(Row {
                frame,
                source_frame,
                source: s.parse().ok()?,
                target: t.parse().ok()?,
                distance_m: f.get(2)?.parse().ok()?,
                overlap: f.get(3)?.parse().ok(),
                status: f.get(4)?.to_string(),
                ok: f.get(8)? == &"yes",
            })
        })
        .collect()
}

/// The demo fleet against simulator ground truth: agent 1 (near the ego) is registered, then
/// tracked frame after frame; pairs beyond any overlap are published as "no registration", never as a pose; no
/// reported pose is wrong; a late agent joins within two frames and a leaving one is paired no more;
/// every stage's latency is reported.
#[test]
fn demo_registers_pairs_and_a_late_agent_joins() {
    let _fleet = common::alone();
    let rec = common::temp_dir("demo-record").join("demo.mcap");
    let text = demo(&["--record", rec.to_str().expect("utf8")]);
    let p = pairs(&text);
    // the recording (`--record`): every kind of message, the pairs with the agents the table has
    let msgs: Vec<fastreg_bag::read::Message> = fastreg_bag::read::Messages::open(&rec, None)
        .expect("the recording")
        .collect::<Result<_, _>>()
        .expect("it reads to the end");
    let count = |t: &str| msgs.iter().filter(|m| &*m.channel.topic == t).count();
    for t in [
        "/fastreg/agent_0/cloud",
        "/fastreg/agent_1/keypoints",
        "/fastreg/pairs",
        "/fastreg/poses",
        "/tf",
        "/fastreg/ground_truth",
    ] {
        assert!(count(t) > 0, "no {t} in the recording");
    }
    assert!(
        count("/fastreg/pairs") * 2 >= p.len(),
        "{} recorded pairs, {} in the table",
        count("/fastreg/pairs"),
        p.len()
    );
    assert!(fastreg_bag::record::layout_path(&rec).is_file());
    assert!(!p.is_empty(), "{text}");
    assert!(p.iter().all(|r| r.target == 0), "ego policy: every pair targets agent 0\n{text}");
    // a track starts only from a verified global registration (published when it is in time)
    let tracked = p.iter().filter(|r| r.source == 1 && r.status == "tracked" && r.ok).count();
    assert!(tracked >= 5, "agent 1's pair is registered, then tracked ({tracked} frames)\n{text}");
    assert!(
        !p.iter().any(|r| (r.distance_m > 60.0 || r.overlap == Some(0.0)) && r.reported()),
        "a pair without overlap is never published as a pose\n{text}"
    );
    assert!(p.iter().any(|r| r.overlap.is_some_and(|o| o > 0.1)), "agent 1 overlaps the ego\n{text}");
    assert!(!p.iter().any(|r| r.reported() && !r.ok), "every reported pose is right\n{text}");
    let first3 = p.iter().filter(|r| r.source == 3).map(|r| r.source_frame).min();
    assert!(first3.is_some_and(|f| (5..=8).contains(&f)), "agent 3 joins at frame 5: first pair {first3:?}\n{text}");
    assert!(!p.iter().any(|r| r.source == 3 && r.source_frame < 5), "agent 3 is not paired before it joins\n{text}");
    assert!(
        !p.iter().any(|r| r.source == 2 && r.source_frame >= 14),
        "agent 2 left at frame 14 and is not paired after it\n{text}"
    );
    // CPU and peak memory per process
    for name in ["encoder", "fusion", "ingest", "matcher"] {
        let row = text.lines().find(|l| l.split_whitespace().next() == Some(name) && l.split_whitespace().count() == 6);
        let rss: Option<f64> = row.and_then(|r| r.split_whitespace().nth(5)).and_then(|v| v.parse().ok());
        assert!(rss.is_some_and(|m| m > 1.0), "{name}: peak RSS in the processes table\n{text}");
    }
    let map = text.lines().find_map(|l| l.strip_prefix("true and fused trajectories with the merged cloud of frame "));
    let map = map.and_then(|l| l.split_once(": ")).map(|(_, p)| std::path::PathBuf::from(p));
    assert!(map.as_ref().is_some_and(|p| std::fs::metadata(p).is_ok_and(|m| m.len() > 10_000)), "the map PNG\n{text}");
    for stage in ["encode + self attention", "match (cross att. + RANSAC)", "sensor → fused pose"] {
        let row = text.lines().find(|l| l.starts_with(stage)).unwrap_or_else(|| panic!("no `{stage}` row\n{text}"));
        let n: usize = row[30..].split_whitespace().next().and_then(|v| v.parse().ok()).expect("count");
        assert!(n > 0, "{row}");
    }
}

/// `fleet bench`, shortened: the sweeps are cast into the cache, the run streams them, and the
/// table has every section, with figures that add up; a pair that GNSS puts beyond range is
/// announced as such and never registered.
#[test]
fn fleet_bench_prints_one_table_from_cast_sweeps() {
    let _fleet = common::alone();
    let cache = common::temp_dir("bench-sweeps");
    let cache_s = cache.display().to_string();
    let records = common::temp_dir("bench-records").join("records.csv");
    let records_s = records.display().to_string();
    let args = [
        "fleet",
        "bench",
        "--agents",
        "3",
        "--seconds",
        "4",
        "--towns",
        "21",
        "--cache",
        &cache_s,
        "--records",
        &records_s,
    ];
    let out = run("fastreg", &args);
    let (text, err) = (String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}\n{err}");
    let num = |line: &str, key: &str| -> Option<f64> {
        let rest = &line[line.find(key)? + key.len()..];
        rest.split_whitespace().next()?.trim_matches(|c: char| c == ',' || c == '(').parse().ok()
    };
    let frames = text.lines().find(|l| l.contains("agent frames published")).unwrap_or_else(|| panic!("{text}"));
    // 3 agents × 20 frames
    assert_eq!(num(frames, "published"), Some(60.0), "{frames}");
    assert!(num(frames, "encoded").is_some_and(|e| e > 0.0 && e <= 60.0), "{frames}");
    let pr = text.lines().find(|l| l.contains("precision of reported poses")).unwrap_or_else(|| panic!("{text}"));
    let precision = num(pr, "poses").unwrap_or(0.0);
    assert!(precision >= 0.99, "{pr}");
    for b in ["0-10 m", "10-20 m", "20-30 m", "> 30 m"] {
        assert!(text.lines().any(|l| l.trim_start().starts_with(b)), "bucket {b}\n{text}");
    }
    // GNSS at the bench's 2 m: agent 2, 50-57 m from the ego, is announced as outside range and
    // never registered, so no pose beyond 30 m is reported
    let est = text
        .lines()
        .find(|l| l.contains("\"outside range by GNSS\" announcements"))
        .unwrap_or_else(|| panic!("{text}"));
    let far: Option<f64> =
        est.split("\"no track yet\" and ").nth(1).and_then(|r| r.split_whitespace().next()?.parse().ok());
    assert!(far.is_some_and(|n| n >= 10.0), "{est}");
    // and in the records, a pair never within 40 m of the ego is never given a pose
    let csv = std::fs::read_to_string(&records).expect("records");
    let mut nearest: std::collections::BTreeMap<String, f64> = Default::default();
    let mut far_frames = 0;
    for row in csv.lines().skip(1) {
        let c: Vec<&str> = row.split(',').collect();
        let (Some(pair), Some(d), Some(status)) =
            (c.get(2).zip(c.get(3)), c.get(4).and_then(|v| v.parse::<f64>().ok()), c.get(6))
        else {
            panic!("a records row: {row}");
        };
        let n = nearest.entry(format!("{}→{}", pair.0, pair.1)).or_insert(f64::INFINITY);
        *n = n.min(d);
        if *n > 40.0 {
            far_frames += 1;
            assert_eq!(*status, "unknown", "a pair never within 40 m: {row}");
        }
    }
    assert!(far_frames >= 10, "{far_frames} frames of pairs never within 40 m\n{csv}");
    for stage in ["encode + self attention", "sensor → fused pose, tracked"] {
        assert!(text.lines().any(|l| l.starts_with(stage)), "{stage}\n{text}");
    }
    for name in ["encoder", "fusion", "ingest", "matcher"] {
        let row = text.lines().find(|l| l.split_whitespace().next() == Some(name) && l.split_whitespace().count() == 6);
        assert!(row.is_some(), "{name} in the processes table\n{text}");
    }
    let swept = std::fs::read_dir(&cache).map(|d| d.flatten().count()).unwrap_or(0);
    assert_eq!(swept, 1, "one drive in the cache");
    let files = |c: &std::path::Path| -> usize {
        std::fs::read_dir(c)
            .into_iter()
            .flatten()
            .flatten()
            .map(|d| std::fs::read_dir(d.path()).map(|f| f.count()).unwrap_or(0))
            .sum()
    };
    assert_eq!(files(&cache), 60, "a sweep per agent and frame");
    let _ = std::fs::remove_dir_all(&cache);
    if let Some(d) = records.parent() {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// `kill -9` of the encoder: the supervisor restarts it and pairs keep coming; nothing else restarts.
#[test]
fn killed_encoder_is_restarted_and_the_fleet_recovers() {
    let _fleet = common::alone();
    let text = demo(&["--kill", "encoder:3"]);
    assert!(text.contains("killed encoder"), "{text}");
    let restarted: Vec<&str> = text.lines().filter(|l| l.starts_with("restarted:")).collect();
    assert_eq!(restarted, vec!["restarted: encoder ×1"], "{text}");
    let p = pairs(&text);
    let last = p.iter().map(|r| r.frame).max().expect("pairs");
    assert!(last >= 15, "pairs continue after the restart (last frame {last})\n{text}");
}

/// Malformed and oversized clouds sent to a running encoder are counted and dropped; the encoder
/// stays up and encodes the next valid cloud.
#[test]
fn encoder_drops_malformed_and_oversized_clouds() {
    let _fleet = common::beside();
    use fastreg_messages::ipc;
    use fastreg_messages::{Header, WirePoint};
    use iceoryx2::prelude::*;
    use std::time::{Duration, Instant};

    let prefix = format!("mal{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let log = common::temp_dir("fleet-malformed").join("encoder.log");
    let log_file = std::fs::File::create(&log).expect("log");
    let mut encoder = std::process::Command::new(common::bin("fastreg"))
        .args(["encoder", "--idle-exit-s", "6"])
        .env(ipc::PREFIX_ENV, &prefix)
        .stderr(log_file)
        .spawn()
        .expect("encoder");
    let config = ipc::config_with_prefix(&prefix).expect("config");
    let node = ipc::node("malformed_test", &config).expect("node");
    let svc = ipc::cloud_service(&node, 9).expect("cloud service");
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(250_000)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .expect("publisher");
    let ev = ipc::event_service(&node, &fastreg_messages::cloud_service(9)).expect("events");
    let notifier = ev.notifier_builder().create().expect("notifier");
    let features = ipc::features_service(&node, 9).expect("features service");
    let sub = features.subscriber_builder().history_request(1).create().expect("subscriber");
    std::thread::sleep(Duration::from_millis(2500)); // the encoder loads its weights and discovers agent 9
    let good = |i: usize| {
        let a = i as f32 * 0.618;
        WirePoint {
            x: 30.0 * (a % 1.0) - 15.0,
            y: 30.0 * ((a * 7.3) % 1.0) - 15.0,
            z: (i % 7) as f32 * 0.3,
            intensity: 0.5,
        }
    };
    let send = |n: usize, header: Header, f: &dyn Fn(usize) -> WirePoint| {
        let mut s = publisher.loan_slice_uninit(n).expect("loan");
        *s.user_header_mut() = header;
        s.write_from_fn(f).send().expect("send");
        notifier.notify_with_custom_event_id(EventId::new(ipc::EV_DATA)).expect("notify");
        std::thread::sleep(Duration::from_millis(600));
    };
    let h = Header { agent: 9, ..Default::default() };
    send(5000, Header { layout: 99, ..h }, &good);
    send(5000, h, &|i| if i == 17 { WirePoint { x: f32::NAN, ..good(i) } } else { good(i) });
    send(250_000, h, &good);
    send(5000, Header { agent: 4, ..h }, &good);
    send(8000, Header { seq: 42, ..h }, &good);
    let t = Instant::now();
    let mut seq = None;
    while t.elapsed() < Duration::from_secs(15) && seq.is_none() {
        if let Ok(Some(s)) = sub.receive()
            && s.user_header().seq == 42
        {
            assert_eq!(s.payload().len(), fastreg_network::DEFAULT_KEYPOINTS);
            seq = Some(42);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = encoder.wait().expect("encoder exit");
    let text = std::fs::read_to_string(&log).expect("log");
    assert_eq!(seq, Some(42), "the valid cloud after the bad ones was encoded\n{text}");
    assert!(status.success(), "the encoder exits cleanly after the bad messages\n{text}");
    let dropped = text.matches("dropped a malformed cloud").count();
    assert_eq!(dropped, 4, "layout, NaN, oversized and wrong-agent clouds are each dropped\n{text}");
    for why in ["layout 99", "point 17 is not finite", "250000 points", "names agent 4"] {
        assert!(text.contains(why), "{why}\n{text}");
    }
}

/// `fastreg stats` with no fleet to watch says so and fails, instead of printing a table of nothing.
#[test]
fn stats_says_when_no_fleet_runs() {
    let _fleet = common::beside();
    let prefix = format!("nofleet{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let out = run("fastreg", &["stats", "--prefix", &prefix, "--duration-s", "1.5", "--interval-s", "0.5"]);
    let (text, err) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(!out.status.success(), "{text}");
    assert!(err.contains("no fleet is running") && text.contains("no fleet is running"), "{text}\n{err}");
    assert!(!text.contains("NaN"), "{text}");
}

/// `fastreg stats` watching a running demo reports every stage's latency and writes a valid trace.
#[test]
fn stats_watches_a_running_fleet_and_writes_a_trace() {
    let _fleet = common::beside();
    let prefix = format!("stats{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let trace = common::temp_dir("fleet-stats").join("trace.json");
    let stats = std::process::Command::new(common::bin("fastreg"))
        .args(["stats", "--prefix", &prefix, "--duration-s", "14", "--quiet", "--trace"])
        .arg(&trace)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("stats");
    std::thread::sleep(std::time::Duration::from_millis(500));
    demo(&["--prefix", &prefix]);
    let out = stats.wait_with_output().expect("stats output");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    let row = text.lines().find(|l| l.starts_with("sensor → pair estimate ")).unwrap_or_else(|| panic!("{text}"));
    let n: usize = row[30..].split_whitespace().next().and_then(|v| v.parse().ok()).expect("count");
    assert!(n > 0, "{text}");
    assert!(text.lines().any(|l| l.starts_with("1 ")), "per-agent row for agent 1\n{text}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&trace).expect("trace")).expect("json");
    let ev = v["traceEvents"].as_array().expect("events");
    assert!(ev.iter().filter(|e| e["ph"] == "X").count() > 0 && ev.iter().all(|e| e["pid"].is_u64()));
}

/// `fastreg fleet up` on a fleet description whose ingest reads a folder per agent (two real KITTI
/// scans, official KITTI weights from the reference folder): the matcher's estimate of the real pair
/// is within the recall thresholds of the KITTI ground truth, and Ctrl-C stops the fleet cleanly.
#[test]
fn fleet_up_registers_a_real_kitti_pair_from_a_folder_source() {
    let _fleet = common::beside();
    use fastreg_messages::ipc;
    use std::time::{Duration, Instant};

    let Some(reference) = common::reference() else { return };
    let real = reference.join("data/real/kitti-ppp");
    let d = common::temp_dir("fleet-folder");
    for (agent, scan) in [(0, "000000.bin"), (1, "000005.bin")] {
        let sub = d.join("scans").join(agent.to_string());
        std::fs::create_dir_all(&sub).expect("dir");
        std::fs::copy(real.join(scan), sub.join(scan)).expect("copy scan");
    }
    let prefix = format!("folder{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let weights = reference.join("checkpoints/fastreg-kitti-checkpoint.pth");
    let source = format!("folder:{}", d.join("scans").display());
    let file = d.join("fleet.toml");
    common::FleetToml::new(&prefix, &weights)
        .process("matcher", "fastreg-matcher", &["--ego", "0", "--global-deadline-ms", "0"])
        .process("encoder", "fastreg-encoder", &[])
        .delay(0.3)
        .process(
            "ingest",
            "fastreg-ingest",
            &["--agents", "0,1", "--source", &source, "--frames", "1", "--rate-hz", "0", "--start-delay-s", "2"],
        )
        .restart("never")
        .write(&file);
    // the deployment's token, given to `fleet up`, so that this test's node joins it first
    let token = ipc::new_token();
    let config = ipc::deployment(&prefix, Some(&token)).expect("config");
    let node = ipc::node("folder_test", &config).expect("node");
    let svc = ipc::pairs_service(&node).expect("pairs");
    let sub = svc.subscriber_builder().create().expect("subscriber");
    let mut up = common::fleet_up(&file, &d.join("logs"), &token, &[]);
    let t = Instant::now();
    let mut got = None;
    while got.is_none() && t.elapsed() < Duration::from_secs(60) {
        // the first frames announce "no track yet"; the first registration follows
        if let Ok(Some(s)) = sub.receive()
            && fastreg_messages::Status::try_from(s.status).is_ok_and(fastreg_messages::Status::is_reported)
        {
            got = Some(*s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: kill(2) on our child: SIGINT is Ctrl-C for the supervisor.
    unsafe {
        libc_kill(up.id() as i32, 2);
    }
    let status = up.wait().expect("fleet exit");
    let m = got.unwrap_or_else(|| panic!("no pair estimate; logs in {}", d.join("logs").display()));
    assert_eq!((m.source, m.target), (1, 0));
    let gt = std::fs::read_to_string(real.join("target_from_source_000005_to_000000.txt")).expect("gt");
    let g: Vec<f64> = gt.split_whitespace().map(|v| v.parse().expect("number")).collect();
    let te = ((m.target_from_source[3] - g[3]).powi(2)
        + (m.target_from_source[7] - g[7]).powi(2)
        + (m.target_from_source[11] - g[11]).powi(2))
    .sqrt();
    // trace(R_estᵀ R_gt)
    let tr: f64 = (0..3).map(|i| (0..3).map(|k| m.target_from_source[k * 4 + i] * g[k * 4 + i]).sum::<f64>()).sum();
    let re = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    assert!(te < 0.6 && re < 5.0, "TE {te:.3} m, RE {re:.3}° (inliers {})", m.inliers);
    assert!(status.success(), "the supervisor stops cleanly on SIGINT: {status}");
}

unsafe extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

/// Weights that fail to load are a configuration error: the encoder and matcher exit with
/// `EX_CONFIG`, are not restarted, and `fleet up` stops at once with a non-zero status that names
/// the process and the file.
#[test]
fn fleet_up_stops_on_weights_that_fail_to_load() {
    let _fleet = common::beside();
    use std::time::{Duration, Instant};

    let d = common::temp_dir("fleet-badweights");
    let weights = d.join("cut.safetensors");
    std::fs::write(&weights, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").expect("weights");
    let prefix = format!("badw{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let fleet = format!(
        r#"prefix = "{prefix}"
weights = "{}"

[[process]]
name = "encoder"
binary = "fastreg-encoder"

[[process]]
name = "matcher"
binary = "fastreg-matcher"
"#,
        weights.display()
    );
    let file = d.join("fleet.toml");
    std::fs::write(&file, fleet).expect("fleet file");
    let t = Instant::now();
    let out = std::process::Command::new(common::bin("fastreg"))
        .args(["fleet", "up"])
        .arg(&file)
        .arg("--logs")
        .arg(d.join("logs"))
        .output()
        .expect("fleet up");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(i32::from(fastreg_messages::EXIT_CONFIG)), "{err}");
    assert!(t.elapsed() < Duration::from_secs(30), "stops at once, {:?}\n{err}", t.elapsed());
    assert!(err.contains("configuration error") && !err.contains("restarting"), "{err}");
    // the process that stopped the fleet was started once, and its log names the file
    let name = if err.contains("matcher stopped") { "matcher" } else { "encoder" };
    let log = std::fs::read_to_string(d.join(format!("logs/{name}.log"))).unwrap_or_default();
    assert!(log.contains("cut.safetensors"), "the log names the file\n{log}");
    assert_eq!(log.matches("configuration").count(), 1, "started once\n{log}");
    let _ = std::fs::remove_dir_all(&d);
}

/// `demo --kill ingest:…`: ingest is never restarted, so the demo stops with a non-zero status that
/// says so, instead of waiting for its timeout.
#[test]
fn demo_fails_when_ingest_is_killed() {
    let _fleet = common::beside();
    let out = run("fastreg", &["demo", "--frames", "40", "--kill", "ingest:4", "--timeout-s", "60"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("ingest") && err.contains("not restarted"), "{err}");
}

/// `fleet soak`, one minute: a process killed every 15 s is restarted, fused poses of new frames
/// flow again within seconds, no agent is lost, and the deployment leaves nothing behind.
#[test]
fn soak_survives_a_kill_every_15_s() {
    let _fleet = common::alone();
    let cache = common::temp_dir("soak-sweeps");
    let cache_s = cache.display().to_string();
    let args = ["fleet", "soak", "--agents", "4", "--seconds", "60", "--kill-every-s", "15", "--cache", &cache_s];
    let out = run("fastreg", &args);
    let (text, err) = (String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}\n{err}");
    let kills: Vec<&str> = text.lines().filter(|l| l.contains("(pid ")).collect();
    assert_eq!(kills.len(), 3, "a kill at 15, 30 and 45 s\n{text}");
    for k in &kills {
        let f: Vec<&str> = k.split_whitespace().collect();
        // name (pid N) at restart recovery dropped
        let restart: Option<f64> = f.get(4).and_then(|v| v.parse().ok());
        let recovery: Option<f64> = f.get(5).and_then(|v| v.parse().ok());
        assert!(restart.is_some_and(|r| r < 5.0), "restarted: {k}\n{text}");
        assert!(recovery.is_some_and(|r| r < 10.0), "recovered: {k}\n{text}");
    }
    assert!(text.contains("agents lost (no pose in the last 10 s): 0"), "{text}");
    assert!(text.contains("left in /dev/shm and /tmp/iceoryx2 after the stop: 0"), "{text}");
    let _ = std::fs::remove_dir_all(&cache);
}

/// `kill -9` of a process that is not restarted (ingest), then of the supervisor itself: the other
/// processes stop on the supervisor's death, the last one out removes what the killed ones left, and
/// no file of the deployment remains.
#[test]
fn kill_9_of_a_process_and_of_the_supervisor_leaves_no_files() {
    let _fleet = common::beside();
    use std::time::{Duration, Instant};
    let d = common::temp_dir("kill9");
    let prefix = format!("knine{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let file = d.join("fleet.toml");
    common::FleetToml::new(&prefix, &fastreg_testkit::shipped_weights())
        .process("fusion", "fastreg-fusion", &["--ego", "0"])
        .process("matcher", "fastreg-matcher", &["--ego", "0"])
        .process("encoder", "fastreg-encoder", &[])
        .delay(0.3)
        .process(
            "ingest",
            "fastreg-ingest",
            &["--agents", "0,1", "--frames", "100", "--rate-hz", "2", "--repeat", "0", "--start-delay-s", "0.5"],
        )
        .restart("never")
        .write(&file);
    let mut up = common::fleet_up(&file, &d.join("logs"), &fastreg_messages::ipc::new_token(), &[]);
    let t = Instant::now();
    let ingest = loop {
        if let Some(&p) = common::children_named(up.id(), "ingest").first()
            && t.elapsed() > Duration::from_secs(6)
        {
            break p;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "no ingest child");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(!common::deployment_files(&prefix).is_empty(), "the running fleet has files");
    // SAFETY: kill(2) on our child and grandchild.
    unsafe {
        libc_kill(ingest, 9);
    }
    std::thread::sleep(Duration::from_secs(2));
    unsafe {
        libc_kill(up.id() as i32, 9);
    }
    let _ = up.wait();
    let t = Instant::now();
    let mut left = common::deployment_files(&prefix);
    while !left.is_empty() && t.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(250));
        left = common::deployment_files(&prefix);
    }
    assert!(left.is_empty(), "left after the fleet died: {left:?} (logs in {})", d.join("logs").display());
}

/// A process started by hand with the fleet's prefix (a stray `fastreg matcher`) lands beside the
/// fleet, not in it: it takes none of the fleet's publisher slots, and after a `kill -9` of the
/// fleet's matcher the restarted one opens its ports and pairs flow again.
#[test]
fn a_stray_process_with_the_prefix_cannot_take_the_fleets_slots() {
    let _fleet = common::beside();
    use fastreg_messages::ipc;
    use std::time::{Duration, Instant};
    let d = common::temp_dir("stray");
    let prefix = format!("stray{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let file = d.join("fleet.toml");
    common::FleetToml::new(&prefix, &fastreg_testkit::shipped_weights())
        .process("matcher", "fastreg-matcher", &["--ego", "0"])
        .process("encoder", "fastreg-encoder", &[])
        .delay(0.3)
        .process(
            "ingest",
            "fastreg-ingest",
            &["--agents", "0,1", "--frames", "100", "--rate-hz", "2", "--repeat", "0", "--start-delay-s", "0.5"],
        )
        .write(&file);
    let token = ipc::new_token();
    let config = ipc::deployment(&prefix, Some(&token)).expect("config");
    let node = ipc::node("stray_test", &config).expect("node");
    let svc = ipc::pairs_service(&node).expect("pairs");
    let sub = svc.subscriber_builder().create().expect("subscriber");
    let mut up = common::fleet_up(&file, &d.join("logs"), &token, &[]);
    // two strays with the fleet's prefix: a matcher (the pairs' publisher) and another one
    let stray = |name: &str| {
        std::process::Command::new(common::bin("fastreg"))
            .args(["matcher", "--ego", "0"])
            .env(ipc::PREFIX_ENV, &prefix)
            .env_remove(ipc::TOKEN_ENV)
            .stderr(std::fs::File::create(d.join(format!("{name}.log"))).expect("log"))
            .spawn()
            .expect("stray")
    };
    let mut strays = vec![stray("stray-1"), stray("stray-2")];
    let pairs_within = |secs: u64| {
        let t = Instant::now();
        let mut n = 0;
        while t.elapsed() < Duration::from_secs(secs) && n < 3 {
            while let Ok(Some(_)) = sub.receive() {
                n += 1;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        n
    };
    assert!(pairs_within(60) >= 3, "no pairs from the fleet; logs in {}", d.join("logs").display());
    let matcher = common::children_named(up.id(), "matcher");
    assert_eq!(matcher.len(), 1, "{matcher:?}");
    // SAFETY: kill(2) on our grandchild.
    unsafe {
        libc_kill(matcher[0], 9);
    }
    std::thread::sleep(Duration::from_secs(1));
    while let Ok(Some(_)) = sub.receive() {}
    assert!(pairs_within(60) >= 3, "no pairs after the restart; logs in {}", d.join("logs").display());
    let log = std::fs::read_to_string(d.join("logs/matcher.log")).unwrap_or_default();
    assert!(!log.contains("ExceedsMaxSupported"), "{log}");
    for s in &mut strays {
        let _ = s.kill();
        let _ = s.wait();
    }
    unsafe {
        libc_kill(up.id() as i32, 2);
    }
    let _ = up.wait();
}

/// A GNSS error that is negative or not a number is a configuration error naming the flag: ingest
/// stops at once with the configuration exit status, before it simulates or opens anything.
#[test]
fn ingest_refuses_a_gnss_error_that_is_not_a_distance() {
    for v in ["-1", "NaN", "inf"] {
        let out = run("fastreg", &["ingest", "--source", "sim", "--frames", "1", &format!("--gnss-sigma-m={v}")]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(i32::from(fastreg_messages::EXIT_CONFIG)), "{v}: {err}");
        assert!(err.contains("--gnss-sigma-m"), "{v}: {err}");
    }
}
