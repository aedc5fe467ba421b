//! Encode and decode of a 6-joint `hil.joint_status`, the 1 kHz message, as the 1 kHz paths
//! do them: encode into a reused buffer, decode fresh or `decode_into` a kept value (the
//! only codec bench: the `lcm` binding adds no codec of its own).

use criterion::{Criterion, criterion_group, criterion_main};
use lcmtypes::{Message, hil::JointStatus};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let s = JointStatus::with_joints(6);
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
