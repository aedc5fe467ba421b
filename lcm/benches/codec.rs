//! Encode and decode of a 6-joint `hil.joint_status`, the 1 kHz message, as the binding
//! does them: encode into a reused buffer, decode fresh or `decode_into` a kept value.

use criterion::{Criterion, criterion_group, criterion_main};
use lcmtypes::Message;
use lcmtypes::hil::JointStatus;
use std::hint::black_box;

fn joint_status() -> JointStatus {
    JointStatus {
        utime: 1_700_000_000_000_000,
        seq: 42,
        command_seq: 41,
        session_id: 7,
        num_joints: 6,
        q_motor: vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
        qd_motor: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        tau_measured: vec![0.01; 6],
        tau_commanded: vec![0.02; 6],
        drive_state: vec![JointStatus::ENABLED; 6],
        fault_code: vec![0; 6],
    }
}

fn bench(c: &mut Criterion) {
    let msg = joint_status();
    let mut buf = vec![0u8; msg.encoded_len()];
    let n = msg.encode(&mut buf).unwrap();
    let mut g = c.benchmark_group("joint_status_6");
    g.bench_function("encode", |b| {
        b.iter(|| black_box(&msg).encode(black_box(&mut buf)).unwrap())
    });
    let bytes = buf[..n].to_vec();
    g.bench_function("decode", |b| {
        b.iter(|| JointStatus::decode(black_box(&bytes)).unwrap())
    });
    let mut slot = JointStatus::default();
    g.bench_function("decode_into", |b| {
        b.iter(|| slot.decode_into(black_box(&bytes)).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
