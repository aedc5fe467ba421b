//! Encode and decode of a 6-joint `hil.joint_status`, the 1 kHz message.

use criterion::{Criterion, criterion_group, criterion_main};
use lcmtypes::{Message, hil::JointStatus};
use std::hint::black_box;

fn status6() -> JointStatus {
    JointStatus {
        utime: 1_000_000,
        seq: 1,
        command_seq: 0,
        session_id: 3,
        num_joints: 6,
        q_motor: vec![0.1; 6],
        qd_motor: vec![0.2; 6],
        tau_measured: vec![0.3; 6],
        tau_commanded: vec![0.4; 6],
        drive_state: vec![JointStatus::ENABLED; 6],
        fault_code: vec![0; 6],
    }
}

fn bench(c: &mut Criterion) {
    let s = status6();
    let mut buf = [0u8; 512];
    let n = s.encode(&mut buf).unwrap();
    c.bench_function("joint_status6/encode", |b| {
        b.iter(|| black_box(&s).encode(black_box(&mut buf)).unwrap())
    });
    c.bench_function("joint_status6/decode", |b| {
        b.iter(|| JointStatus::decode(black_box(&buf[..n])).unwrap())
    });
    let mut scratch = JointStatus::default();
    c.bench_function("joint_status6/decode_into", |b| {
        b.iter(|| scratch.decode_into(black_box(&buf[..n])).unwrap())
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
