//! The link between vehicles, on loopback with mutual TLS and access control, in one process with
//! two zenoh sessions ("vehicles"): bytes per frame (f16, f32), encode and decode time, link
//! latency from publish on one vehicle to the sample sent into the other's iceoryx2 bus (p50 / p99
//! / max), and frames per second sustained for 8 remote agents at 5 Hz and flat out.
//!
//! `cargo bench -p fastreg-benches --bench link [-- SECONDS]`

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fastreg_link::config::{AgentMap, LinkConfig, PeerConfig};
use fastreg_link::zenoh::Wait;
use fastreg_link::{Bus, Link, key};
use fastreg_messages::wire::{self, Precision};
use fastreg_messages::{FeatureRow, Header, MAX_KEYPOINTS as KEYPOINTS, ipc, realtime_ns};

const AGENTS: u32 = 8;

fn cfg(dir: &std::path::Path, me: &str, peer: &str, listen: Option<u16>, connect: Option<u16>) -> LinkConfig {
    let mut c = LinkConfig::with_fleet_certs(me, dir);
    c.export = if me == "veh-b" { (0..AGENTS).collect() } else { vec![] };
    c.max_age_ms = 1000.0;
    c.listen = listen.map(|p| format!("tls/127.0.0.1:{p}")).into_iter().collect();
    c.connect = connect.map(|p| format!("tls/127.0.0.1:{p}")).into_iter().collect();
    c.peers = vec![PeerConfig {
        name: peer.into(),
        agents: (0..AGENTS).map(|a| AgentMap { remote: a, local: 100 + a }).collect(),
    }];
    c.validate().expect("valid");
    c
}

fn rows(seed: u32) -> Vec<FeatureRow> {
    (0..KEYPOINTS)
        .map(|i| {
            let mut r = FeatureRow { xyz: [i as f32 * 0.1, -(i as f32) * 0.05, 1.5], ..Default::default() };
            for (j, v) in r.f.iter_mut().enumerate() {
                *v = ((i * 131 + j * 7 + seed as usize) as f32 * 0.013).sin();
            }
            r
        })
        .collect()
}

fn q(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

fn main() {
    let secs: f64 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(10.0);
    let dir = std::env::temp_dir().join(format!("fastreg-bench-link-{}", std::process::id()));
    fastreg_link::certs::make(&dir, &["veh-a".into(), "veh-b".into()], 1).expect("certs");
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port();
    let (ca, cb) = (cfg(&dir, "veh-a", "veh-b", Some(port), None), cfg(&dir, "veh-b", "veh-a", None, Some(port)));

    // sizes and codec cost
    let mut tx = Link::new(cb.clone());
    let h = Header { agent: 3, seq: 1, ..Default::default() };
    let r = rows(0);
    let f16 = tx.features_frame(&h, &r);
    let mut c32 = cb.clone();
    c32.precision = Precision::F32;
    let f32b = Link::new(c32).features_frame(&h, &r);
    let n = 200;
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(tx.features_frame(&h, &r));
    }
    let enc_us = t.elapsed().as_secs_f64() / n as f64 * 1e6;
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(wire::decode(&f16).expect("decode"));
    }
    let dec_us = t.elapsed().as_secs_f64() / n as f64 * 1e6;
    println!("bytes per frame: f16 {} B, f32 {} B (raw voxelised cloud ~1.9 MB at 120k points)", f16.len(), f32b.len());
    println!("encode {enc_us:.0} µs, decode + checks {dec_us:.0} µs per frame (f16)");

    // two vehicles: veh-b publishes, veh-a receives, checks and injects into its bus
    let prefix = format!("benchlink{}_", std::process::id());
    let sa = fastreg_link::open_session(&ca).expect("veh-a");
    let sb = fastreg_link::open_session(&cb).expect("veh-b");
    let sub = sa
        .declare_subscriber(format!("{}/**", fastreg_link::KEY_ROOT))
        .with(fastreg_link::zenoh::handlers::RingChannel::new(256))
        .wait()
        .expect("subscriber");
    let publ = sb
        .declare_publisher(key("veh-b", "features"))
        .congestion_control(fastreg_link::zenoh::qos::CongestionControl::Block)
        .express(true)
        .wait()
        .expect("publisher");
    std::thread::sleep(Duration::from_millis(1500));
    let lat = Arc::new(Mutex::new(Vec::<f64>::new()));
    let injected = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let rx = {
        let (lat, injected, stop, ca, prefix) =
            (lat.clone(), injected.clone(), stop.clone(), ca.clone(), prefix.clone());
        std::thread::spawn(move || {
            let config = ipc::config_with_prefix(&prefix).expect("config");
            let node = ipc::node("bench_link", &config).expect("node");
            let mut link = Link::new(ca);
            let mut bus = Bus::new(&node);
            while !stop.load(Ordering::Relaxed) {
                match sub.recv_timeout(Duration::from_millis(50)) {
                    Ok(Some(s)) => {
                        let bytes = s.payload().to_bytes();
                        if let Some(d) = link.receive(s.key_expr().as_str(), &bytes)
                            && bus.inject(&d)
                        {
                            let sent = wire::decode(&bytes).expect("decoded once already").envelope.sent_ns;
                            lat.lock().expect("lock").push((realtime_ns() - sent) as f64 * 1e-6);
                            injected.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Ok(None) => {}
                    Err(_) => break,
                }
            }
            link.rejected
        })
    };
    let frames: Vec<Vec<FeatureRow>> = (0..AGENTS).map(rows).collect();
    let mut run = |hz: f64, secs: f64| -> (usize, usize, f64) {
        injected.store(0, Ordering::Relaxed);
        lat.lock().expect("lock").clear();
        let t = Instant::now();
        let mut sent = 0usize;
        let mut k = 0u64;
        while t.elapsed().as_secs_f64() < secs {
            let due = Duration::from_secs_f64(k as f64 / hz);
            if hz > 0.0
                && let Some(w) = due.checked_sub(t.elapsed())
            {
                std::thread::sleep(w);
            }
            for a in 0..AGENTS {
                let mut h = Header { agent: a, seq: k, ..Default::default() };
                h.stamps_ns[0] = fastreg_messages::now_ns();
                publ.put(tx.features_frame(&h, &frames[a as usize])).wait().expect("put");
                sent += 1;
            }
            k += 1;
        }
        std::thread::sleep(Duration::from_millis(500));
        (sent, injected.load(Ordering::Relaxed) as usize, t.elapsed().as_secs_f64() - 0.5)
    };
    for (label, hz) in [("8 agents at 5 Hz", 5.0), ("8 agents flat out", f64::INFINITY)] {
        let (sent, got, el) = run(hz, secs);
        let mut l = lat.lock().expect("lock").clone();
        if l.is_empty() {
            println!("{label}: nothing arrived");
            continue;
        }
        println!(
            "{label}: {sent} sent, {got} injected in {el:.1} s = {:.1} frames/s ({:.1} MB/s); latency p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            got as f64 / el,
            got as f64 * f16.len() as f64 / el / 1e6,
            q(&mut l, 0.5),
            q(&mut l, 0.99),
            q(&mut l, 1.0)
        );
    }
    stop.store(true, Ordering::Relaxed);
    let rejected = rx.join().expect("receiver");
    println!("rejected by the receiver: {rejected:?}");
    sa.close().wait().expect("close");
    sb.close().wait().expect("close");
    ipc::remove_leftovers(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
}
