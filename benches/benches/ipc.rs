//! IPC overhead per message over iceoryx2 (publish → receive, one process, two nodes): a 120k-point
//! cloud and 512 × 128 features, each loaned, written, sent, notified and received. What the fleet's
//! processes pay per hop on top of their compute.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use fastreg_messages::ipc;
use fastreg_messages::{FeatureRow, Header, MAX_KEYPOINTS as KEYPOINTS, WirePoint};
use iceoryx2::prelude::*;

fn ipc_overhead(c: &mut Criterion) {
    let prefix = format!("bench{}_", std::process::id());
    let config = ipc::config_with_prefix(&prefix).expect("config");
    let tx = ipc::node("bench_tx", &config).expect("node");
    let rx = ipc::node("bench_rx", &config).expect("node");
    let mut g = c.benchmark_group("ipc");

    let n = 120_000;
    let svc = ipc::cloud_service(&tx, 1).expect("service");
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(n)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .expect("publisher");
    let sub = ipc::cloud_service(&rx, 1).expect("service").subscriber_builder().create().expect("subscriber");
    let ev = ipc::event_service(&tx, &fastreg_messages::cloud_service(1)).expect("events");
    let notifier = ev.notifier_builder().create().expect("notifier");
    let listener = ipc::event_service(&rx, &fastreg_messages::cloud_service(1))
        .expect("events")
        .listener_builder()
        .create()
        .expect("l");
    let points: Vec<WirePoint> = (0..n).map(|i| WirePoint { x: i as f32, y: 1.0, z: 2.0, intensity: 0.5 }).collect();
    g.bench_function("cloud 120k points: loan + copy in + send + notify + wake + receive", |b| {
        b.iter(|| {
            let mut s = publisher.loan_slice_uninit(n).expect("loan");
            *s.user_header_mut() = Header::default();
            s.write_from_slice(&points).send().expect("send");
            notifier.notify().expect("notify");
            listener.timed_wait(|_| {}, core::time::Duration::from_secs(1)).expect("wait");
            let r = sub.receive().expect("receive").expect("a sample");
            black_box(r.payload()[n - 1]);
        })
    });

    let fsvc = ipc::features_service(&tx, 1).expect("service");
    let fpub = fsvc.publisher_builder().initial_max_slice_len(KEYPOINTS).create().expect("publisher");
    let fsub = ipc::features_service(&rx, 1).expect("service").subscriber_builder().create().expect("subscriber");
    let rows = vec![FeatureRow::default(); KEYPOINTS];
    g.bench_function("features 512 x 128: loan + copy in + send + receive", |b| {
        b.iter(|| {
            let mut s = fpub.loan_slice_uninit(KEYPOINTS).expect("loan");
            *s.user_header_mut() = Header::default();
            s.write_from_slice(&rows).send().expect("send");
            let r = fsub.receive().expect("receive").expect("a sample");
            black_box(r.payload()[KEYPOINTS - 1].f[0]);
        })
    });
    g.finish();
    drop((sub, publisher, svc, fsub, fpub, fsvc, notifier, listener, ev));
    drop((tx, rx));
    ipc::remove_leftovers(&prefix);
}

criterion_group!(benches, ipc_overhead);
criterion_main!(benches);
