//! Cost of one 1 kHz cycle of the protocol cores (no bus, no IO): the master encodes three
//! RPDOs and a SYNC, three drives apply them and answer with TPDOs, the master decodes them.

#[path = "../tests/common/mod.rs"]
mod common;

use canopen::busload::BusLayout;
use canopen::cia301::SdoRequest;
use canopen::protocol::{DriveProtocol, JointCommand, MitProtocol, MitRanges};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

fn cycle(c: &mut Criterion) {
    let mut sim = common::Sim::new(3);
    sim.boot_and_arm();
    let mut now = sim.now;
    let common::Sim { master, drives, .. } = &mut sim;
    c.bench_function("master + 3 drives, one cycle", |b| {
        b.iter(|| {
            now = now.add_micros(1000);
            for i in 0..3 {
                let _ = master.set_torque(i, black_box(0.25));
            }
            master.cycle(now);
            while let Some(f) = master.poll_transmit() {
                for d in drives.iter_mut() {
                    d.handle_frame(now, &f);
                }
            }
            for d in drives.iter_mut() {
                while let Some(f) = d.poll_transmit() {
                    master.handle_frame(now, &f);
                }
                while d.poll_event().is_some() {}
            }
            while master.poll_event().is_some() {}
        })
    });
}

fn codecs(c: &mut Criterion) {
    let mit = MitProtocol::new(1, 1, 0, MitRanges::default()).unwrap();
    let cmd = JointCommand {
        position_rad: 0.3,
        velocity_rad_s: -1.0,
        kp: 20.0,
        kd: 0.5,
        torque_nm: 1.0,
    };
    c.bench_function("MIT encode", |b| {
        b.iter(|| mit.encode_command(black_box(&cmd)))
    });
    let f = canopen::Frame::new(0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]).unwrap();
    c.bench_function("SDO request decode", |b| {
        b.iter(|| SdoRequest::decode(black_box(&f)))
    });
    let l = BusLayout::default_classic();
    c.bench_function("bus load of the default layout", |b| {
        b.iter(|| black_box(&l).load())
    });
}

criterion_group!(benches, cycle, codecs);
criterion_main!(benches);
