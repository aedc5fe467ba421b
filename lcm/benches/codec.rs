//! Encode and decode of a 6-joint `hil.joint_status`, the 1 kHz message, as the binding
//! does them: encode into a reused buffer, decode fresh or `decode_into` a kept value.

use criterion::{Criterion, criterion_group, criterion_main};
use lcmtypes::Message;
use lcmtypes::hil::JointStatus;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let msg = JointStatus::with_joints(6);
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
