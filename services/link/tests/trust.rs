//! zenoh with the link's configuration, in-process on loopback: mutual TLS admits only certificates
//! of the fleet CA, and access control lets a vehicle publish only under its own name.

use std::time::{Duration, Instant};

use fastreg_link::config::{AgentMap, LinkConfig, PeerConfig};
use fastreg_link::zenoh::Wait;
use fastreg_link::{certs, key, open_session};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port()
}

fn cfg(dir: &std::path::Path, me: &str, peers: &[&str], listen: Option<u16>, connect: Option<u16>) -> LinkConfig {
    let mut c = LinkConfig::with_fleet_certs(me, dir);
    c.listen = listen.map(|p| format!("tls/127.0.0.1:{p}")).into_iter().collect();
    c.connect = connect.map(|p| format!("tls/127.0.0.1:{p}")).into_iter().collect();
    c.peers = peers
        .iter()
        .enumerate()
        .map(|(i, p)| PeerConfig { name: (*p).into(), agents: vec![AgentMap { remote: 0, local: 10 + i as u32 }] })
        .collect();
    c.validate().expect("valid");
    c
}

#[test]
fn only_fleet_certificates_connect_and_each_vehicle_publishes_only_under_its_name() {
    let root = std::env::temp_dir().join(format!("fastreg-trust-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (fleet, rogue) = (root.join("fleet"), root.join("rogue"));
    certs::make(&fleet, &["veh-a".into(), "veh-b".into(), "veh-c".into()], 2).expect("fleet certs");
    // a certificate named like a fleet member, signed by another CA
    certs::make(&rogue, &["veh-b".into()], 2).expect("rogue certs");
    let port = free_port();
    let a = open_session(&cfg(&fleet, "veh-a", &["veh-b"], Some(port), None)).expect("a");
    let sub = a.declare_subscriber("fastreg/link/**").wait().expect("subscriber");
    let b = open_session(&cfg(&fleet, "veh-b", &["veh-a"], None, Some(port))).expect("b");
    // veh-c has a fleet certificate but is not one of a's peers
    let c = open_session(&cfg(&fleet, "veh-c", &["veh-a"], None, Some(port))).expect("c");
    let r = open_session(&cfg(&rogue, "veh-b", &["veh-a"], None, Some(port))).expect("rogue");
    // let the sessions form and the subscriber's declaration propagate
    std::thread::sleep(Duration::from_millis(1500));
    let t = Instant::now();
    let mut got = std::collections::BTreeSet::new();
    while t.elapsed() < Duration::from_secs(4) {
        b.put(key("veh-b", "hello"), b"from b".to_vec()).wait().expect("put");
        b.put(key("veh-c", "hello"), b"b spoofing c".to_vec()).wait().expect("put");
        c.put(key("veh-c", "hello"), b"from c".to_vec()).wait().expect("put");
        r.put(key("veh-b", "hello"), b"from the rogue".to_vec()).wait().expect("put");
        std::thread::sleep(Duration::from_millis(100));
        while let Ok(Some(s)) = sub.try_recv() {
            got.insert(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned());
        }
    }
    assert!(got.contains("from b"), "the configured peer gets through: {got:?}");
    assert_eq!(got.len(), 1, "nothing else does: {got:?}");
    for s in [b, c, r, a] {
        s.close().wait().expect("close");
    }
    let _ = std::fs::remove_dir_all(&root);
}
