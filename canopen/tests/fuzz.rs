//! Property tests: decoders take arbitrary frames without panicking; master and virtual drives
//! never panic on arbitrary frame sequences and keep their torque invariants.

mod common;

use canopen::cia301::{
    Address, Emcy, Expedited, Heartbeat, Nmt, NodeId, SdoRequest, SdoResponse, Sync,
};
use canopen::cia402::{PowerStateMachine, State, decode_command};
use canopen::frame::FD_LENGTHS;
use canopen::protocol::{
    Cia402Cst, DriveProtocol, JointCommand, MitProtocol, MitRanges, Rpdo1, Tpdo1,
    torque_to_permille,
};
use canopen::{Frame, Instant};
use common::*;
use proptest::prelude::*;

/// Ids the nodes 1..=3 react to, plus anything else.
fn arb_id() -> impl Strategy<Value = u16> {
    prop_oneof![
        3 => prop::sample::select(vec![
            0x000, 0x080, 0x081, 0x082, 0x083, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203,
            0x581, 0x582, 0x583, 0x601, 0x602, 0x603, 0x701, 0x702, 0x703,
        ]),
        1 => 0u16..=0x7FF,
    ]
}

fn arb_frame() -> impl Strategy<Value = Frame> {
    (
        arb_id(),
        prop::collection::vec(any::<u8>(), 0..=64),
        0u8..8,
        any::<bool>(),
    )
        .prop_map(|(id, data, kind, brs)| match kind {
            0 => Frame::remote(id, data.len().min(8) as u8).unwrap(),
            1 => Frame::error(id, &data),
            2 => {
                let n = FD_LENGTHS
                    .iter()
                    .copied()
                    .filter(|&l| l <= data.len())
                    .max()
                    .unwrap();
                Frame::new_fd(id, &data[..n], brs).unwrap()
            }
            _ => Frame::new(id, &data[..data.len().min(8)]).unwrap(),
        })
}

/// Frames that look like CANopen traffic: SDO requests with valid-ish addresses, NMT, SYNC.
fn arb_canopen_frame() -> impl Strategy<Value = Frame> {
    let sdo = (
        1u8..=3,
        any::<u8>(),
        0x1000u16..0x6100,
        0u8..4,
        any::<u32>(),
    )
        .prop_map(|(n, cmd, index, sub, v)| {
            let i = index.to_le_bytes();
            let d = v.to_le_bytes();
            Frame::new(
                0x600 + n as u16,
                &[cmd, i[0], i[1], sub, d[0], d[1], d[2], d[3]],
            )
            .unwrap()
        });
    let nmt = (
        prop::sample::select(vec![1u8, 2, 0x80, 0x81, 0x82, 7]),
        0u8..4,
    )
        .prop_map(|(c, n)| Frame::new(0, &[c, n]).unwrap());
    let rpdo = (1u16..=3, any::<u16>(), any::<i16>()).prop_map(|(n, cw, t)| {
        let c = cw.to_le_bytes();
        let t = t.to_le_bytes();
        Frame::new(0x200 + n, &[c[0], c[1], t[0], t[1]]).unwrap()
    });
    prop_oneof![
        2 => arb_frame(),
        2 => sdo,
        1 => nmt,
        3 => rpdo,
        2 => Just(Sync { counter: None }.encode()),
    ]
}

#[derive(Clone, Debug)]
enum Op {
    ToMaster(Frame),
    ToDrive(usize, Frame),
    Broadcast(Frame),
    Cycles(u8),
    Wait(u16),
    Arm,
    Disarm,
    QuickStop,
    FaultReset,
    Torque(usize, f64),
    Fault(usize, u16),
    Silent(usize, bool),
}

fn arb_op() -> impl Strategy<Value = Op> {
    let torque = prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(-f64::INFINITY),
        -1e6f64..1e6,
        -5.0f64..5.0
    ];
    prop_oneof![
        3 => arb_canopen_frame().prop_map(Op::ToMaster),
        3 => (0usize..3, arb_canopen_frame()).prop_map(|(i, f)| Op::ToDrive(i, f)),
        2 => arb_canopen_frame().prop_map(Op::Broadcast),
        4 => (1u8..20).prop_map(Op::Cycles),
        1 => (1u16..3000).prop_map(Op::Wait),
        2 => Just(Op::Arm),
        1 => Just(Op::Disarm),
        1 => Just(Op::QuickStop),
        1 => Just(Op::FaultReset),
        3 => (0usize..4, torque).prop_map(|(i, t)| Op::Torque(i, t)),
        1 => (0usize..3, any::<u16>()).prop_map(|(i, c)| Op::Fault(i, c)),
        1 => (0usize..3, any::<bool>()).prop_map(|(i, s)| Op::Silent(i, s)),
    ]
}

fn fuzz_cases(default: u32) -> u32 {
    std::env::var("CANOPEN_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn check_invariants(sim: &Sim) {
    for d in &sim.drives {
        let od = d.od();
        let max = od.get(od.slot(0x6072, 0).unwrap());
        let t = d.applied_torque_permille() as i64;
        assert!(t.abs() <= max, "applied {t} beyond 0x6072 = {max}");
        if t != 0 {
            assert_eq!(
                d.state(),
                State::OperationEnabled,
                "torque outside Operation Enabled"
            );
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: fuzz_cases(256), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn decoders_never_panic(f in arb_frame()) {
        let _ = Nmt::decode(&f);
        let _ = Heartbeat::decode(&f);
        let _ = Sync::decode(&f);
        let _ = Emcy::decode(&f);
        let _ = SdoRequest::decode(&f);
        let _ = SdoResponse::decode(&f);
        let _ = Rpdo1::decode(f.data());
        let _ = Tpdo1::decode(f.data(), false);
        let _ = Tpdo1::decode(f.data(), true);
        let node = NodeId::new(((f.id() & 0x7F) as u8).max(1)).unwrap();
        for fd in [None, Some(true)] {
            let cst = Cia402Cst::new(node, 1.5, 1000, 4096, fd).unwrap();
            let _ = cst.decode_feedback(&f);
        }
        let mit = MitProtocol::new(f.data().first().copied().unwrap_or(1), 1, f.id(), MitRanges::default()).unwrap();
        if let Ok(fb) = mit.decode_feedback(&f) {
            let r = MitRanges::default();
            prop_assert!(fb.position_rad >= r.p_min - 1e-9 && fb.position_rad <= r.p_max + 1e-9);
            prop_assert!(fb.torque_nm >= r.t_min - 1e-9 && fb.torque_nm <= r.t_max + 1e-9);
        }
        if f.data().len() >= 2 {
            let w = u16::from_le_bytes([f.data()[0], f.data()[1]]);
            let _ = State::from_statusword(w);
            let _ = decode_command(w);
        }
    }

    #[test]
    fn codecs_round_trip(n in 1u8..=127, code in any::<u16>(), reg in any::<u8>(), m in any::<[u8; 5]>(),
                         index in any::<u16>(), sub in any::<u8>(), v in any::<u32>(), len in 1u8..=4) {
        let node = NodeId::new(n).unwrap();
        let e = Emcy { node, error_code: code, error_register: reg, manufacturer: m };
        prop_assert_eq!(Emcy::decode(&e.encode()), Ok(e));
        let addr = Address { index, sub };
        let mask = if len == 4 { u32::MAX } else { (1u32 << (8 * len)) - 1 };
        let req = SdoRequest::Download { addr, data: Expedited::from_value(v & mask, len) };
        let (back_node, back) = SdoRequest::decode(&req.encode(node)).unwrap();
        prop_assert_eq!(back_node, node);
        match back {
            SdoRequest::Download { addr: a, data } => {
                prop_assert_eq!(a, addr);
                prop_assert_eq!(data.len, Some(len));
                prop_assert_eq!(data.value(), v & mask);
            }
            other => prop_assert!(false, "{:?}", other),
        }
    }

    #[test]
    fn torque_scaling_respects_sign_and_limit(nm in -100.0f64..100.0, rated in 0.01f64..50.0, max in 0u16..5000) {
        let (p, clamped) = torque_to_permille(nm, rated, max).unwrap();
        prop_assert!((p as i32).abs() <= max as i32);
        prop_assert!(p == 0 || (p > 0) == (nm > 0.0));
        let exact = nm / rated * 1000.0;
        if !clamped {
            prop_assert!((p as f64 - exact).abs() <= 0.5 + 1e-9);
        }
    }

    #[test]
    fn mit_encode_is_total_and_flags_clamping(p in -20.0f64..20.0, v in -100.0f64..100.0,
                                              kp in -10.0f64..600.0, kd in -1.0f64..6.0, t in -30.0f64..30.0) {
        let m = MitProtocol::new(1, 1, 0, MitRanges::default()).unwrap();
        let r = MitRanges::default();
        let e = m.encode_command(&JointCommand { position_rad: p, velocity_rad_s: v, kp, kd, torque_nm: t }).unwrap();
        let inside = (r.p_min..=r.p_max).contains(&p) && (r.v_min..=r.v_max).contains(&v)
            && (0.0..=r.kp_max).contains(&kp) && (0.0..=r.kd_max).contains(&kd)
            && (r.t_min..=r.t_max).contains(&t);
        prop_assert_eq!(e.clamped, !inside);
        prop_assert_eq!(e.frame.len(), 8);
    }

    #[test]
    fn state_machine_never_panics(cws in prop::collection::vec((any::<u16>(), 0i64..8, 0u8..4), 0..200)) {
        let mut m = PowerStateMachine::new();
        m.initialised();
        for (cw, qs, ev) in cws {
            match ev {
                0 => { m.fault(); }
                1 => { m.stop_complete(qs); }
                _ => { m.on_controlword(cw, qs); }
            }
            prop_assert!(State::from_statusword(m.state().statusword_bits()) == Some(m.state()));
        }
    }
}

proptest! {
    // CANOPEN_FUZZ_CASES raises the case count for a longer soak.
    #![proptest_config(ProptestConfig { cases: fuzz_cases(96), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn master_and_drives_survive_arbitrary_sequences(ops in prop::collection::vec(arb_op(), 1..120)) {
        use canopen::bus::CanBus;
        // The feedback-loss watchdog on at its most sensitive useful setting, so trips happen.
        let mut sim = Sim::with(3, |m| m.feedback_loss_cycles = 3, |_| {});
        sim.boot();
        let mut raw = sim.bus.attach();
        for op in ops {
            match op {
                Op::ToMaster(f) => { let now = sim.now; sim.master.handle_frame(now, &f); }
                Op::ToDrive(i, f) => { let now = sim.now; sim.drives[i].handle_frame(now, &f); }
                Op::Broadcast(f) => { let _ = raw.send(&f); }
                Op::Cycles(n) => sim.run_ms(n as u32),
                Op::Wait(us) => {
                    sim.now = sim.now.add_micros(us as u64);
                    let now = sim.now;
                    sim.master.handle_timeout(now);
                    for d in &mut sim.drives { d.handle_timeout(now); }
                }
                Op::Arm => { let _ = sim.master.arm(); }
                Op::Disarm => sim.master.disarm(),
                Op::QuickStop => sim.master.quick_stop(),
                Op::FaultReset => sim.master.fault_reset(),
                Op::Torque(i, t) => { let _ = sim.master.set_torque(i, t); }
                Op::Fault(i, c) => { let now = sim.now; sim.drives[i].raise_fault(now, c); }
                Op::Silent(i, s) => sim.drives[i].set_silent(s),
            }
            sim.pump();
            while raw.try_recv().ok().flatten().is_some() {}
            check_invariants(&sim);
            // The master never commands torque unless armed.
            if !sim.master.is_armed() {
                sim.log.clear();
                sim.run_ms(1);
                for (_, f) in &sim.log {
                    if (0x201..=0x203).contains(&f.id()) {
                        prop_assert_eq!(&f.data()[2..4], &[0, 0]);
                    }
                }
            }
        }
        let _ = Instant::ZERO;
    }
}
