//! The Bridge core against VirtualDrives on two in-memory buses under simulated time:
//! boot, arming, units, and every safety case of the bridge (issue 7).

mod common;

use canopen::cia402::{State, cw};
use canopen::master::{ArmError, MasterEvent, StopCause};
use canopen::{Frame, Instant};
use common::{CONFIG, Sim};
use hil_bridge::bridge::{CommandRefused, DriveSummary, OperatorRefused};
use hil_bridge::{Bridge, Command, Config, ConfigError, Event, Mode, Operator, Trip};
use std::f64::consts::{FRAC_PI_2, TAU};

fn all_states(sim: &Sim) -> Vec<State> {
    sim.joints.iter().map(|j| j.drive.state()).collect()
}

/// Asserts that every drive's last RPDO carries quick stop and zero torque.
fn assert_all_quick_stopped(sim: &Sim) {
    for (b, n) in [(0, 1), (0, 2), (1, 1), (1, 2)] {
        assert_eq!(
            sim.last_rpdo(b, n),
            Some((cw::QUICK_STOP, 0)),
            "bus {b} node {n}"
        );
    }
}

#[test]
fn boot_then_arm_reaches_operation_enabled_with_a_new_session() {
    let mut sim = Sim::new();
    sim.boot();
    // Booted but not armed: the drives stay in Switch On Disabled.
    sim.run_ms(20);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::SwitchOnDisabled)
    );
    let s1 = sim.arm();
    assert_eq!(s1, 1);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::OperationEnabled)
    );
    assert!(sim.events.contains(&Event::Armed { session_id: 1 }));
    sim.bridge
        .handle_operator(sim.now, Operator::Disarm)
        .unwrap();
    sim.run_ms(3);
    assert_eq!(sim.bridge.session_id(), 0);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::SwitchOnDisabled)
    );
    assert_eq!(sim.arm(), 2, "every ARM issues a new session id");
}

#[test]
fn no_torque_before_arming() {
    let mut sim = Sim::new();
    sim.boot();
    let t0 = sim.now.add_micros(1);
    for _ in 0..20 {
        let c = Command {
            seq: sim.seq + 1,
            session_id: 0,
            mode: Mode::Torque,
            tau_motor: &[1.0; 4],
        };
        sim.seq += 1;
        assert_eq!(
            sim.bridge.handle_command(sim.now, &c),
            Err(CommandRefused::NotArmed)
        );
        sim.run_ms(1);
    }
    let t = sim.torques_since(t0);
    assert_eq!(t.len(), 80, "4 drives x 20 cycles");
    assert!(t.iter().all(|&p| p == 0), "{t:?}");
    assert!(
        sim.joints
            .iter()
            .all(|j| j.drive.applied_torque_permille() == 0)
    );
    assert_eq!(sim.bridge.counters().wrong_session, 20);
}

#[test]
fn torque_scaling_and_sign_reach_0x6071() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    // j0: 1 Nm / 2 Nm rated = 500; j1 direction -1: -500; j2: 2 / 4 = 500; j3: -(-0.5) / 2 = 250.
    sim.tau = Some(vec![1.0, 1.0, 2.0, -0.5]);
    sim.run_ms(2);
    let applied: Vec<i16> = sim
        .joints
        .iter()
        .map(|j| j.drive.applied_torque_permille())
        .collect();
    assert_eq!(applied, vec![500, -500, 500, 250]);
    assert_eq!(sim.last_rpdo(0, 2), Some((cw::ENABLE_OPERATION, -500)));
    // The status reports what was sent, in the controller's sign convention.
    let s = sim.statuses.last().unwrap();
    assert_eq!(s.tau_commanded, vec![1.0, 1.0, 2.0, -0.5]);
    // 0x6077 reports the applied torque; the bridge converts it back to controller units.
    assert_eq!(s.tau_measured, vec![1.0, 1.0, 2.0, -0.5]);
    assert!(s.drive_state.iter().all(|&d| d == DriveSummary::Enabled));
}

#[test]
fn feedback_in_motor_radians_with_direction_gear_and_host_velocity() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    // A constant 4 counts per 1 ms cycle on every drive.
    let start = 1024;
    for k in 0..200 {
        for j in &mut sim.joints {
            j.counts = Some(start + 4 * k);
        }
        sim.run_ms(1);
    }
    let s = sim.statuses.last().unwrap();
    // The drive samples the position set before the SYNC of the cycle that produced it.
    let counts = (start + 4 * 199) as f64;
    let rad = counts * TAU / 4096.0;
    let want_q = [rad, -rad, 10.0 * rad, -rad];
    for (i, (&q, w)) in s.q_motor.iter().zip(want_q).enumerate() {
        assert!((q - w).abs() < 1e-9, "joint {i}: q {q} want {w}");
    }
    let v = 4000.0 * TAU / 4096.0; // 6.136 rad/s
    let want_qd = [v, -v, 10.0 * v, -v];
    for (i, (&qd, w)) in s.qd_motor.iter().zip(want_qd).enumerate() {
        assert!(
            (qd - w).abs() < 1e-6 * w.abs(),
            "joint {i}: qd {qd} want {w}"
        );
    }
    // Sanity of the units: a quarter turn is pi/2.
    assert!((1024.0 * TAU / 4096.0 - FRAC_PI_2).abs() < 1e-12);
}

#[test]
fn out_of_limit_commands_are_clamped_and_reported() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![10.0, -10.0, 1.0, 0.0]);
    sim.run_ms(5);
    // max_torque_nm 3 of rated 2 = 1500 per mille; j1's -10 becomes +3 Nm after the sign flip.
    assert_eq!(sim.last_rpdo(0, 1), Some((cw::ENABLE_OPERATION, 1500)));
    assert_eq!(sim.last_rpdo(0, 2), Some((cw::ENABLE_OPERATION, 1500)));
    assert_eq!(sim.bridge.counters().clamped, 10, "2 joints x 5 commands");
    let clamped: Vec<_> = sim
        .events
        .iter()
        .filter(|e| matches!(e, Event::CommandClamped { .. }))
        .collect();
    assert_eq!(clamped.len(), 1, "one event per run of clamped commands");
    assert!(matches!(
        clamped[0],
        Event::CommandClamped { joint: 0, requested_nm } if *requested_nm == 10.0
    ));
}

#[test]
fn non_finite_commands_are_refused_and_zero_every_joint() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(3);
    assert_eq!(sim.joints[0].drive.applied_torque_permille(), 500);
    sim.tau = Some(vec![1.0, f64::NAN, 1.0, 1.0]);
    let t0 = sim.now.add_micros(1);
    sim.run_ms(3);
    let t = sim.torques_since(t0);
    assert!(t.iter().all(|&p| p == 0), "{t:?}");
    assert_eq!(sim.bridge.counters().non_finite, 3);
    assert!(
        sim.events
            .contains(&Event::CommandRefused(CommandRefused::NonFinite(1)))
    );
    for bad in [f64::INFINITY, f64::NEG_INFINITY] {
        assert_eq!(
            sim.command(&[0.0, 0.0, bad, 0.0]),
            Err(CommandRefused::NonFinite(2))
        );
    }
    // Finite again: accepted.
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(2);
    assert_eq!(sim.joints[0].drive.applied_torque_permille(), 500);
}

#[test]
fn stale_command_stream_gives_zero_torque_then_quick_stop() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(3);
    let last_cmd = sim.now;
    sim.tau = None;
    sim.run_ms(8);
    let rpdos = |dt_ms: u64| -> Vec<(u16, i16)> {
        let t = last_cmd.add_micros(dt_ms * 1000);
        sim.sent
            .iter()
            .filter(|(at, b, f)| *at == t && *b == 0 && f.id() == 0x201)
            .map(|(_, _, f)| rpdo1(f))
            .collect()
    };
    // Ages 1..3 ms: still the last torque. The first cycle older than 3 ms: zero torque.
    assert_eq!(rpdos(3), vec![(cw::ENABLE_OPERATION, 500)]);
    assert_eq!(rpdos(4), vec![(cw::ENABLE_OPERATION, 0)]);
    assert_eq!(rpdos(5), vec![(cw::ENABLE_OPERATION, 0)]);
    // Older than watchdog_quick_stop_us (5 ms): quick stop on every drive.
    assert_eq!(rpdos(6), vec![(cw::QUICK_STOP, 0)]);
    assert_eq!(sim.safety_stops(), vec![Trip::Watchdog]);
    assert_all_quick_stopped(&sim);
    assert!(
        sim.events
            .iter()
            .any(|e| matches!(e, Event::CommandStale { age_us: 4000 }))
    );
    assert_eq!(sim.bridge.counters().watchdog_cycles, 2);
}

#[test]
fn lost_heartbeat_quick_stops_every_drive_on_every_bus() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![0.5; 4]);
    // Heartbeats stop, TPDOs keep coming: only the heartbeat consumer can see it.
    sim.joints[3].drive.set_heartbeat_muted(true);
    let t0 = sim.now;
    sim.run_ms(300);
    let stops = sim.safety_stops();
    assert_eq!(stops.len(), 1, "{stops:?}");
    let Trip::Drive {
        bus: 1,
        node: Some(n),
        cause: StopCause::HeartbeatLost,
    } = stops[0]
    else {
        panic!("{stops:?}")
    };
    assert_eq!(n.get(), 2);
    assert_all_quick_stopped(&sim);
    assert_eq!(sim.joints[0].drive.state(), State::QuickStopActive);
    assert_eq!(sim.joints[0].drive.applied_torque_permille(), 0);
    assert!(sim.now.micros_since(t0) >= 250_000);
    // Its feedback never stopped.
    assert!(sim.statuses.last().unwrap().fresh[3]);
}

/// (bus, node, controlword) of every RPDO1 the bridge sent at `at`, sorted.
fn controlwords_at(sim: &Sim, at: Instant) -> Vec<(usize, u16, u16)> {
    let mut v: Vec<_> = sim
        .sent
        .iter()
        .filter(|(t, _, f)| *t == at && (0x201..=0x27F).contains(&f.id()))
        .map(|(_, b, f)| {
            (
                *b,
                f.id() - 0x200,
                u16::from_le_bytes([f.data()[0], f.data()[1]]),
            )
        })
        .collect();
    v.sort_unstable();
    v
}

fn all_at(cw: u16) -> Vec<(usize, u16, u16)> {
    vec![(0, 1, cw), (0, 2, cw), (1, 1, cw), (1, 2, cw)]
}

/// `timeouts.feedback_loss_cycles` of the test config (the default).
const FEEDBACK_LOSS_CYCLES: u64 = 10;

/// Runs the feedback-loss limit and one cycle more from `t0`, the cycle before the first
/// unanswered SYNC: the limit-th cycle still enables every drive, the next quick-stops every
/// drive of both buses at once.
fn assert_quick_stop_after_feedback_loss(sim: &mut Sim, t0: Instant) {
    sim.run_ms(FEEDBACK_LOSS_CYCLES as u32 + 1);
    let at = |k: u64| t0.add_micros(k * 1000);
    assert_eq!(
        controlwords_at(sim, at(FEEDBACK_LOSS_CYCLES)),
        all_at(cw::ENABLE_OPERATION)
    );
    assert_eq!(
        controlwords_at(sim, at(FEEDBACK_LOSS_CYCLES + 1)),
        all_at(cw::QUICK_STOP)
    );
}

#[test]
fn lost_tpdos_quick_stop_every_bus_at_the_tenth_missed_cycle_and_need_reset_and_arm() {
    let mut sim = Sim::new();
    assert_eq!(
        sim.bridge.config().timeouts.feedback_loss_cycles as u64,
        FEEDBACK_LOSS_CYCLES
    );
    sim.boot_and_arm();
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(5);
    // Nine lost TPDOs of joint 2 (bus 1, the last bus the bridge cycles), then a fresh one.
    sim.joints[2].drive.inject_drop_tpdo(9);
    sim.run_ms(20);
    assert!(sim.safety_stops().is_empty(), "{:?}", sim.safety_stops());
    assert_eq!(
        sim.statuses[sim.statuses.len() - 20..]
            .iter()
            .filter(|s| !s.fresh[2])
            .count(),
        9
    );
    // Joint 2 keeps its heartbeat but sends no TPDO from the next SYNC (at t0 + 1 ms) on.
    sim.joints[2].drive.inject_drop_tpdo(u32::MAX);
    let t0 = sim.now;
    let missed0 = sim.bridge.poll_bridge_status(sim.now.add_micros(1_000_000));
    let missed0 = missed0.unwrap().drives[2].missed_feedback;
    // The SYNC of cycle 10 (t0 + 10 ms) is the tenth unanswered one; it still enables. The
    // next cycle closes it.
    assert_quick_stop_after_feedback_loss(&mut sim, t0);
    let at = |k: u64| t0.add_micros(k * 1000);
    assert!(
        sim.torques_since(at(FEEDBACK_LOSS_CYCLES + 1))
            .iter()
            .all(|&t| t == 0)
    );
    let stops = sim.safety_stops();
    let [
        Trip::Drive {
            bus: 1,
            node: Some(n),
            cause: StopCause::FeedbackLost,
        },
    ] = stops[..]
    else {
        panic!("{stops:?}")
    };
    assert_eq!(n.get(), 1);
    assert!(sim.events.iter().any(|e| matches!(
        e,
        Event::Drive {
            bus: 1,
            event: MasterEvent::FeedbackLost { .. }
        }
    )));
    assert_eq!(sim.bridge.counters().safety_stops, 1);
    assert_eq!(sim.bridge.counters().feedback_losses, 1);
    let r = sim
        .bridge
        .poll_bridge_status(sim.now.add_micros(2_000_000))
        .unwrap()
        .clone();
    assert_eq!(r.latched, Some(stops[0]));
    assert_eq!(r.drives[2].missed_feedback - missed0, FEEDBACK_LOSS_CYCLES);
    // Nothing re-enables itself: ARM is refused while latched, and after FAULT_RESET while
    // the drive still sends no feedback.
    sim.run_ms(300);
    assert!(matches!(
        sim.bridge.handle_operator(sim.now, Operator::Arm),
        Err(OperatorRefused::Latched(_))
    ));
    sim.bridge
        .handle_operator(sim.now, Operator::FaultReset)
        .unwrap();
    sim.run_ms(5);
    assert_eq!(
        sim.bridge.handle_operator(sim.now, Operator::Arm),
        Err(OperatorRefused::Drive {
            bus: 1,
            err: ArmError::FeedbackLost(1)
        })
    );
    assert!(
        sim.joints
            .iter()
            .all(|j| j.drive.applied_torque_permille() == 0)
    );
    // The PDO path is back: FAULT_RESET and a new ARM give torque again.
    sim.joints[2].drive.inject_drop_tpdo(0);
    sim.run_ms(2);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::SwitchOnDisabled)
    );
    sim.arm();
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(2);
    assert_eq!(sim.joints[2].drive.applied_torque_permille(), 125);
    assert_eq!(sim.safety_stops().len(), 1);
}

#[test]
fn silent_drive_is_caught_by_feedback_loss_long_before_its_heartbeat() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(5);
    sim.joints[1].drive.set_silent(true);
    let t0 = sim.now;
    assert_quick_stop_after_feedback_loss(&mut sim, t0);
    let stops = sim.safety_stops();
    assert!(
        matches!(
            stops[..],
            [Trip::Drive {
                bus: 0,
                node: Some(n),
                cause: StopCause::FeedbackLost,
            }] if n.get() == 2
        ),
        "{stops:?}"
    );
    // 11 ms after the silence, not the 250 ms of the heartbeat timeout, which still reports
    // it later without a second stop.
    sim.run_ms(300);
    assert!(sim.events.iter().any(|e| matches!(
        e,
        Event::Drive {
            bus: 0,
            event: MasterEvent::HeartbeatLost { .. }
        }
    )));
    assert_eq!(sim.safety_stops().len(), 1);
    assert_eq!(sim.bridge.counters().safety_stops, 1);
    assert_eq!(sim.bridge.counters().feedback_losses, 1);
}

#[test]
fn drive_fault_and_emcy_quick_stop_every_bus_within_two_cycles() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(2);
    let t_fault = sim.now;
    sim.joints[0].drive.raise_fault(sim.now, 0x2310);
    sim.pump();
    sim.run_ms(2);
    let stops = sim.safety_stops();
    assert!(
        matches!(
            stops[..],
            [Trip::Drive {
                bus: 0,
                cause: StopCause::Emergency(0x2310),
                ..
            }]
        ),
        "{stops:?}"
    );
    // The other bus's drives got quick stop in the first cycle after the fault.
    let first = sim
        .sent
        .iter()
        .find(|(at, b, f)| *at > t_fault && *b == 1 && f.id() == 0x201)
        .map(|(at, _, f)| {
            (
                at.micros_since(t_fault),
                u16::from_le_bytes([f.data()[0], f.data()[1]]),
            )
        });
    assert_eq!(first, Some((1000, cw::QUICK_STOP)));
    assert_eq!(sim.joints[2].drive.state(), State::QuickStopActive);
    let s = sim.statuses.last().unwrap();
    assert_eq!(s.fault_code[0], 0x2310);
    assert_eq!(s.drive_state[0], DriveSummary::Fault);
    assert_eq!(s.session_id, 0);
}

#[test]
fn error_frame_on_one_bus_quick_stops_the_other() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(2);
    // CAN_ERR_BUSOFF class (0x40) as the adapter hands it over.
    sim.bridge
        .handle_frame(sim.now, 0, &Frame::error(0x40, &[0; 8]));
    sim.run_ms(1);
    assert!(matches!(
        sim.safety_stops()[..],
        [Trip::Drive {
            bus: 0,
            node: None,
            cause: StopCause::BusError(0x40)
        }]
    ));
    assert_eq!(sim.last_rpdo(1, 1), Some((cw::QUICK_STOP, 0)));
    assert_eq!(sim.last_rpdo(1, 2), Some((cw::QUICK_STOP, 0)));
}

#[test]
fn adapter_bus_fault_quick_stops_the_other_bus() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.bridge.handle_bus_fault(sim.now, 1);
    sim.run_ms(1);
    assert_eq!(sim.safety_stops(), vec![Trip::BusFault { bus: 1 }]);
    assert_eq!(sim.last_rpdo(0, 1), Some((cw::QUICK_STOP, 0)));
    sim.run_ms(1);
    let r = sim
        .bridge
        .poll_bridge_status(sim.now.add_micros(1_000_000))
        .unwrap();
    assert!(r.buses[1].faulted && !r.buses[0].faulted);
}

#[test]
fn nothing_re_enables_itself_fault_reset_and_arm_required() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    let old = sim.bridge.session_id();
    sim.joints[1].drive.raise_fault(sim.now, 0x7300);
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(500);
    // Commands keep coming with the old session id: all refused, nothing enabled.
    let c = Command {
        seq: 10_000,
        session_id: old,
        mode: Mode::Torque,
        tau_motor: &[0.5; 4],
    };
    assert!(matches!(
        sim.bridge.handle_command(sim.now, &c),
        Err(CommandRefused::NotArmed)
    ));
    assert!(
        sim.joints
            .iter()
            .all(|j| j.drive.state() != State::OperationEnabled)
    );
    assert!(
        sim.joints
            .iter()
            .all(|j| j.drive.applied_torque_permille() == 0)
    );
    assert!(matches!(
        sim.bridge.handle_operator(sim.now, Operator::Arm),
        Err(OperatorRefused::Latched(Trip::Drive { .. }))
    ));
    sim.bridge
        .handle_operator(sim.now, Operator::FaultReset)
        .unwrap();
    sim.run_ms(5);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::SwitchOnDisabled),
        "{:?}",
        all_states(&sim)
    );
    let new = sim.arm();
    assert!(new > old);
    sim.tau = Some(vec![0.5; 4]);
    sim.run_ms(2);
    assert_eq!(sim.joints[0].drive.applied_torque_permille(), 250);
}

#[test]
fn wrong_session_and_non_rising_seq_are_refused_and_counted() {
    let mut sim = Sim::new();
    let session = sim.boot_and_arm();
    let at = sim.now;
    let cmd = |seq, session_id| Command {
        seq,
        session_id,
        mode: Mode::Torque,
        tau_motor: &[1.0; 4],
    };
    let b = &mut sim.bridge;
    let last = sim.seq;
    assert!(b.handle_command(at, &cmd(last + 1, session)).is_ok());
    assert_eq!(
        b.handle_command(at, &cmd(last + 2, session + 1)),
        Err(CommandRefused::WrongSession {
            got: session + 1,
            current: session
        })
    );
    assert_eq!(
        b.handle_command(at, &cmd(last + 1, session)),
        Err(CommandRefused::StaleSeq {
            got: last + 1,
            last: last + 1
        })
    );
    assert!(b.handle_command(at, &cmd(last, session)).is_err());
    let short = Command {
        seq: last + 5,
        session_id: session,
        mode: Mode::Torque,
        tau_motor: &[1.0; 3],
    };
    assert_eq!(
        b.handle_command(at, &short),
        Err(CommandRefused::WrongLength { got: 3, want: 4 })
    );
    let c = b.counters();
    assert_eq!((c.wrong_session, c.stale_seq, c.wrong_length), (1, 2, 1));
    // Gaps in seq are fine (it only has to rise).
    assert!(b.handle_command(at, &cmd(last + 100, session)).is_ok());
    // A ZERO_TORQUE command in the session is accepted and sends zero.
    let z = Command {
        seq: last + 101,
        session_id: session,
        mode: Mode::ZeroTorque,
        tau_motor: &[1.0; 4],
    };
    assert!(b.handle_command(at, &z).is_ok());
    sim.tau = None;
    sim.run_ms(1);
    assert_eq!(sim.last_rpdo(0, 1), Some((cw::ENABLE_OPERATION, 0)));
}

#[test]
fn operator_quick_stop_latches() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.bridge
        .handle_operator(sim.now, Operator::QuickStop)
        .unwrap();
    sim.run_ms(2);
    assert_eq!(sim.safety_stops(), vec![Trip::Operator]);
    assert_all_quick_stopped(&sim);
    assert!(sim.bridge.handle_operator(sim.now, Operator::Arm).is_err());
}

#[test]
fn config_above_the_bus_load_ceiling_is_refused() {
    // Four drives on one classic 1 Mbit/s bus at 1 kHz: SYNC 55 + 4 x 95 (RPDO) + 4 x 135
    // (TPDO) bit times per ms = 97.5 % worst case.
    let mut four = String::from("[[bus]]\nname = \"a\"\ninterface = \"can0\"\n");
    for n in 1..=4 {
        four += &format!(
            "[[joint]]\nname = \"j{n}\"\nbus = \"a\"\nnode = {n}\nrated_torque_nm = 2.0\n\
             counts_per_rev = 4096\nmax_torque_nm = 2.0\n"
        );
    }
    let cfg = Config::from_toml(&four).unwrap();
    let err = Bridge::new(cfg, 1).err().expect("refused");
    let ConfigError::BusLoad { bus, why } = &err else {
        panic!("{err}")
    };
    assert_eq!(bus, "a");
    assert!(why.contains("97.") && why.contains("80.0 %"), "{why}");
    // The shipped two-bus layout is below: 2 drives = 51.5 % + heartbeats.
    let b = Bridge::new(Config::from_toml(CONFIG).unwrap(), 1).unwrap();
    for (_, load) in b.worst_case_loads() {
        assert!((0.515..0.52).contains(&load), "{load}");
    }
    // A lower ceiling refuses the two-bus layout too.
    let low = format!("busload_ceiling = 0.5\n{CONFIG}");
    assert!(Bridge::new(Config::from_toml(&low).unwrap(), 1).is_err());
}

#[test]
fn every_cycle_has_fresh_feedback_and_status_counts_missing_tpdos() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![0.1; 4]);
    let (c0, f0, n0) = (
        sim.bridge.counters().cycles,
        sim.bridge.counters().fresh_cycles,
        sim.statuses.len(),
    );
    sim.run_ms(1000);
    let c = sim.bridge.counters();
    assert_eq!(c.cycles - c0, 1000);
    assert_eq!(c.fresh_cycles - f0, 1000);
    assert_eq!(sim.statuses.len() - n0, 1000, "one status per cycle");
    // Five lost TPDOs of one drive: five statuses with that joint stale, the others fresh.
    sim.joints[2].drive.inject_drop_tx(5);
    let n1 = sim.statuses.len();
    sim.run_ms(20);
    let stale: Vec<_> = sim.statuses[n1..].iter().filter(|s| !s.fresh[2]).collect();
    assert_eq!(stale.len(), 5);
    assert!(stale.iter().all(|s| s.fresh[0] && s.fresh[1] && s.fresh[3]));
    let seqs: Vec<i64> = sim.statuses[n1..].iter().map(|s| s.seq).collect();
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "status seq rises by one"
    );
}

/// Armed with 0.1 Nm on every joint for 200 ms, the report due during boot drained: the next
/// report covers one 100 ms window from now.
fn armed_at_a_report_window() -> Sim {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![0.1; 4]);
    sim.run_ms(200);
    let _ = sim.bridge.poll_bridge_status(sim.now);
    sim
}

#[test]
fn bridge_status_reports_loads_heartbeats_and_counters() {
    let mut sim = armed_at_a_report_window();
    sim.run_ms(100);
    let r = sim.bridge.poll_bridge_status(sim.now).expect("due").clone();
    assert!(
        sim.bridge.poll_bridge_status(sim.now).is_none(),
        "once per period"
    );
    assert_eq!(r.session_id, 1);
    for b in &r.buses {
        // Every frame counted at its worst-case length: matches the configured layout.
        assert!((b.measured_load - b.worst_case_load).abs() < 0.01, "{b:?}");
        assert!(b.tx_frames > 0 && b.rx_frames > 0 && b.error_frames == 0);
    }
    for d in &r.drives {
        assert_eq!(d.state, Some(State::OperationEnabled));
        assert_eq!(d.controlword, cw::ENABLE_OPERATION);
        assert!(d.heartbeat_age_us.unwrap() <= 100_000, "{d:?}");
    }
}

#[test]
fn frames_the_adapter_could_not_send_use_no_bus_time_and_count_as_dropped() {
    let mut sim = armed_at_a_report_window();
    // Bus b's adapter refuses every RPDO1 of node 2 (a full queue) for one 100 ms window.
    sim.unsendable = Some((1, 0x202));
    sim.run_ms(100);
    let r = sim.bridge.poll_bridge_status(sim.now).expect("due").clone();
    let (a, b) = (&r.buses[0], &r.buses[1]);
    assert!((a.measured_load - a.worst_case_load).abs() < 0.01, "{a:?}");
    // 100 RPDOs of 4 bytes (95 bit times each) never went out: 9.5 ms of 100 ms.
    let rpdo_s = canopen::busload::frame_time_s(canopen::busload::Bitrate::CLASSIC_1M, 4, false);
    assert_eq!(rpdo_s, 95e-6);
    let want = b.worst_case_load - 100.0 * rpdo_s / 0.1;
    assert!((b.measured_load - want).abs() < 0.01, "{b:?}, want {want}");
    assert_eq!(b.tx_dropped, 100, "{b:?}");
    assert_eq!(a.tx_dropped, 0, "{a:?}");
    // Counted frames are frames on the bus.
    let on_bus = sim.sent.iter().filter(|(_, bus, _)| *bus == 1).count() as u64;
    assert_eq!(b.tx_frames, on_bus);
}

#[test]
fn a_burst_faster_than_the_bit_rate_reads_as_a_full_bus_and_a_backlog_not_above_100_percent() {
    // vcan carries frames as fast as they come: after a stall a virtual drive answered a
    // backlog of SYNCs at once (a 60 s guest bench read 100.5 % and 102.8 %). A real 1 Mbit/s
    // bus carries them one after another; the reading must be what it would carry.
    let mut sim = armed_at_a_report_window();
    sim.run_ms(90);
    // 500 8-byte frames (135 us each: 67.5 ms of bus time) in one read, 10 ms before the
    // window ends; TPDO2 of node 1, which the bridge does not map.
    let f = canopen::Frame::new(0x281, &[0; 8]).unwrap();
    for _ in 0..500 {
        sim.bridge.handle_frame(sim.now, 0, &f);
    }
    let mut w = Vec::new();
    for _ in 0..3 {
        sim.run_ms(if w.is_empty() { 10 } else { 100 });
        let r = sim.bridge.poll_bridge_status(sim.now).expect("due");
        w.push((
            r.buses[0].measured_load,
            r.buses[0].max_backlog_us,
            r.buses[1].clone(),
        ));
    }
    let normal = w[2].2.worst_case_load;
    // Window 1: 90 ms of normal traffic, then the bus full for the last 10 ms.
    assert!(
        w[0].0 <= 1.0 && (w[0].0 - (0.9 * normal + 0.1)).abs() < 0.01,
        "{w:?}"
    );
    // The backlog: the burst plus the cycles queued behind it.
    assert!((67_000..75_000).contains(&w[0].1), "{w:?}");
    // Window 2: full all along (what did not fit), never above 1.
    assert!(w[1].0 <= 1.0 && w[1].0 > 0.999, "{w:?}");
    // Window 3: the rest drains; over the three windows every frame counts once.
    let total: f64 = w.iter().map(|x| x.0 * 0.1).sum();
    assert!(
        (total - (0.3 * normal + 0.0675)).abs() < 0.002,
        "{total} {w:?}"
    );
    // The other bus saw none of it.
    assert_eq!(w[0].2.max_backlog_us, w[1].2.max_backlog_us);
    assert!(w[1].2.max_backlog_us < 1000, "{w:?}");
}

#[test]
fn shipped_configs_load_and_fit_the_ceiling() {
    for (file, buses, joints) in [("bridge.toml", 2, 6), ("bridge-planar2dof.toml", 1, 2)] {
        let path = format!("{}/{file}", env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(&path).unwrap();
        let cfg = Config::from_toml(&text).unwrap_or_else(|e| panic!("{path}: {e}"));
        let b = Bridge::new(cfg, 1).unwrap_or_else(|e| panic!("{path}: {e}"));
        assert_eq!((b.num_buses(), b.num_joints()), (buses, joints));
        // Three drives per classic bus: 55 + 3 x 95 + 3 x 135 bit times per ms + heartbeats.
        for (_, load) in b.worst_case_loads() {
            assert!(load < 0.8, "{file}: {load}");
        }
    }
}

/// (controlword, target torque) of every RPDO1 the bridge sent at or after `t`.
fn rpdos_since(sim: &Sim, t: Instant) -> Vec<(u16, i16)> {
    sim.sent
        .iter()
        .filter(|(at, _, f)| *at >= t && (0x201..=0x27F).contains(&f.id()))
        .map(|(_, _, f)| {
            let d = f.data();
            (
                u16::from_le_bytes([d[0], d[1]]),
                i16::from_le_bytes([d[2], d[3]]),
            )
        })
        .collect()
}

/// (controlword, target torque) of an RPDO1.
fn rpdo1(f: &Frame) -> (u16, i16) {
    let d = f.data();
    (
        u16::from_le_bytes([d[0], d[1]]),
        i16::from_le_bytes([d[2], d[3]]),
    )
}

/// (controlword, target torque) of the RPDO1 to bus 0 node 1 at `at`.
fn rpdo_at(sim: &Sim, at: Instant) -> Option<(u16, i16)> {
    sim.sent
        .iter()
        .find(|(t, b, f)| *t == at && *b == 0 && f.id() == 0x201)
        .map(|(_, _, f)| rpdo1(f))
}

fn entered_operation_enabled(sim: &Sim) -> bool {
    sim.events.iter().any(|e| {
        matches!(
            e,
            Event::Drive {
                event: MasterEvent::StateChanged {
                    to: Some(State::OperationEnabled),
                    ..
                },
                ..
            }
        )
    })
}

#[test]
fn arm_holds_the_drives_in_switched_on_with_zero_torque_until_the_first_command() {
    let mut sim = Sim::new();
    sim.boot();
    let t_arm = sim.now;
    let s = sim.arm_only();
    let n0 = sim.statuses.len();
    sim.run_ms(400);
    assert!(
        all_states(&sim).iter().all(|&s| s == State::SwitchedOn),
        "{:?}",
        all_states(&sim)
    );
    assert!(!entered_operation_enabled(&sim));
    let r = rpdos_since(&sim, t_arm.add_micros(1));
    assert_eq!(r.len(), 4 * 400);
    assert!(
        r.iter()
            .all(|&(c, t)| t == 0 && (c == cw::SHUTDOWN || c == cw::SWITCH_ON)),
        "{r:?}"
    );
    assert!(
        sim.joints
            .iter()
            .all(|j| j.drive.applied_torque_permille() == 0)
    );
    // No watchdog before the first command: 400 ms without one, the session is open.
    assert!(sim.safety_stops().is_empty(), "{:?}", sim.safety_stops());
    assert_eq!(sim.bridge.counters().watchdog_cycles, 0);
    assert!(
        !sim.events
            .iter()
            .any(|e| matches!(e, Event::CommandStale { .. }))
    );
    assert_eq!(sim.bridge.session_id(), s);
    assert!(sim.bridge.arming());
    // The controller sees the session, and the drives Ready, in every joint status.
    assert!(sim.statuses[n0..].iter().all(|st| st.session_id == s));
    let last = sim.statuses.last().unwrap();
    assert!(last.drive_state.iter().all(|&d| d == DriveSummary::Ready));
    // The first command: Operation Enabled at its SYNC, its torque from the next one.
    sim.tau = Some(vec![1.0; 4]);
    let t1 = sim.now.add_micros(1000);
    sim.run_ms(3);
    assert!(sim.events.contains(&Event::FirstCommand {
        session_id: s,
        waited_us: 401_000
    }));
    assert!(!sim.bridge.arming());
    assert_eq!(controlwords_at(&sim, t1), all_at(cw::ENABLE_OPERATION));
    assert_eq!(rpdo_at(&sim, t1), Some((cw::ENABLE_OPERATION, 0)));
    assert_eq!(
        rpdo_at(&sim, t1.add_micros(1000)),
        Some((cw::ENABLE_OPERATION, 500))
    );
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::OperationEnabled)
    );
    let applied: Vec<i16> = sim
        .joints
        .iter()
        .map(|j| j.drive.applied_torque_permille())
        .collect();
    assert_eq!(applied, vec![500, -500, 250, -500]);
}

#[test]
fn a_zero_torque_first_command_enables_too() {
    let mut sim = Sim::new();
    sim.boot();
    let s = sim.arm_only();
    sim.run_ms(50);
    let z = Command {
        seq: 1,
        session_id: s,
        mode: Mode::ZeroTorque,
        tau_motor: &[1.0; 4],
    };
    sim.bridge.handle_command(sim.now, &z).unwrap();
    sim.run_ms(2);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::OperationEnabled)
    );
    assert!(
        sim.joints
            .iter()
            .all(|j| j.drive.applied_torque_permille() == 0)
    );
}

#[test]
fn no_command_within_the_arming_timeout_disarms_without_a_latch_and_a_new_arm_works() {
    let mut sim = Sim::new();
    assert_eq!(sim.bridge.config().timeouts.arming_timeout_ms, 500);
    sim.boot();
    let t_arm = sim.now;
    let s = sim.arm_only();
    sim.run_ms(500);
    // 500 ms after ARM is not older than the timeout yet.
    assert_eq!(sim.bridge.session_id(), s);
    sim.run_ms(1);
    assert!(sim.events.contains(&Event::ArmTimedOut {
        session_id: s,
        waited_us: 501_000
    }));
    assert_eq!(sim.bridge.session_id(), 0);
    assert_eq!(sim.bridge.latched(), None);
    assert!(sim.safety_stops().is_empty(), "{:?}", sim.safety_stops());
    assert_eq!(
        controlwords_at(&sim, t_arm.add_micros(501_000)),
        all_at(cw::DISABLE_VOLTAGE)
    );
    assert!(rpdos_since(&sim, t_arm).iter().all(|&(_, t)| t == 0));
    let c = sim.bridge.counters();
    assert_eq!(
        (c.arm_timeouts, c.safety_stops, c.watchdog_cycles),
        (1, 0, 0)
    );
    sim.run_ms(3);
    assert!(
        all_states(&sim)
            .iter()
            .all(|&s| s == State::SwitchOnDisabled)
    );
    assert_eq!(sim.statuses.last().unwrap().session_id, 0);
    let r = sim
        .bridge
        .poll_bridge_status(sim.now.add_micros(1_000_000))
        .unwrap();
    assert_eq!(
        (r.latched, r.session_id, r.counters.arm_timeouts),
        (None, 0, 1)
    );
    // Nothing latched: a new ARM works at once, and its commands give torque.
    assert_eq!(sim.arm(), s + 1);
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(2);
    assert_eq!(sim.joints[0].drive.applied_torque_permille(), 500);
    assert_eq!(sim.bridge.counters().arm_timeouts, 1);
}

#[test]
fn the_watchdog_runs_from_the_first_command_as_in_a_running_session() {
    let mut sim = Sim::new();
    sim.boot();
    sim.arm_only();
    sim.run_ms(300);
    // One command, then none.
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(1);
    let last_cmd = sim.now;
    sim.tau = None;
    sim.run_ms(8);
    let at = |ms: u64| rpdo_at(&sim, last_cmd.add_micros(ms * 1000)).unwrap();
    let eo = cw::ENABLE_OPERATION;
    // The command's own SYNC enables; ages 1..3 ms carry its torque, 4 and 5 ms zero torque,
    // older than watchdog_quick_stop_us (5 ms) a quick stop.
    let got: Vec<_> = (0..=6).map(at).collect();
    assert_eq!(
        got,
        vec![
            (eo, 0),
            (eo, 500),
            (eo, 500),
            (eo, 500),
            (eo, 0),
            (eo, 0),
            (cw::QUICK_STOP, 0)
        ]
    );
    assert_eq!(sim.safety_stops(), vec![Trip::Watchdog]);
    assert!(sim.events.contains(&Event::CommandStale { age_us: 4000 }));
    assert_eq!(sim.bridge.counters().watchdog_cycles, 2);
    assert_eq!(sim.bridge.counters().arm_timeouts, 0);
}

#[test]
fn arm_during_a_session_is_refused_and_repeated_arms_cannot_hold_torque() {
    let mut sim = Sim::new();
    let s = sim.boot_and_arm();
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(3);
    let last_cmd = sim.now;
    // The controller stops; ARM comes every 2 ms, more often than watchdog_us.
    sim.tau = None;
    let mut refusals = Vec::new();
    for _ in 0..10 {
        refusals.push(sim.bridge.handle_operator(sim.now, Operator::Arm));
        sim.run_ms(2);
    }
    // Refused while the session runs (ARMs at 0, 2 and 4 ms), then latched by the watchdog
    // of that session, which the ARMs did not restart.
    assert_eq!(
        refusals[..3],
        [Err(OperatorRefused::AlreadyArmed { session_id: s }); 3]
    );
    assert!(
        refusals[3..]
            .iter()
            .all(|r| *r == Err(OperatorRefused::Latched(Trip::Watchdog))),
        "{refusals:?}"
    );
    assert_eq!(sim.bridge.counters().arms_refused, 10);
    let at = |ms: u64| rpdo_at(&sim, last_cmd.add_micros(ms * 1000)).unwrap();
    let eo = cw::ENABLE_OPERATION;
    assert_eq!(
        (1..=6).map(at).collect::<Vec<_>>(),
        vec![
            (eo, 500),
            (eo, 500),
            (eo, 500),
            (eo, 0),
            (eo, 0),
            (cw::QUICK_STOP, 0)
        ]
    );
    assert!(
        sim.torques_since(last_cmd.add_micros(4000))
            .iter()
            .all(|&t| t == 0)
    );
    assert_eq!(sim.safety_stops(), vec![Trip::Watchdog]);
    // The session kept its id until the trip ended it.
    let ids: Vec<i64> = sim
        .statuses
        .iter()
        .rev()
        .take(20)
        .map(|st| st.session_id)
        .collect();
    assert!(ids.iter().all(|&i| i == s || i == 0), "{ids:?}");
}

#[test]
fn an_arm_refused_part_way_leaves_no_session_state_and_no_torque() {
    let mut sim = Sim::new();
    sim.boot_and_arm();
    sim.tau = Some(vec![1.0; 4]);
    sim.run_ms(3);
    // The drives are reset under a commanding controller; bus b's node 1 does not answer.
    sim.joints[2].drive.set_silent(true);
    sim.bridge.start(sim.now);
    sim.run_ms(20);
    assert!(!sim.bridge.all_operational());
    let t = sim.now;
    // Bus a's drives are ready, bus b's are not: refused at bus 1, after bus 0 was armed.
    assert_eq!(
        sim.bridge.handle_operator(sim.now, Operator::Arm),
        Err(OperatorRefused::Drive {
            bus: 1,
            err: ArmError::NotOperational(1)
        })
    );
    sim.run_ms(5);
    assert_eq!(sim.bridge.session_id(), 0);
    assert!(!sim.bridge.arming());
    let bus_a: Vec<_> = sim
        .sent
        .iter()
        .filter(|(at, b, f)| *at > t && *b == 0 && (0x201..=0x202).contains(&f.id()))
        .map(|(_, _, f)| u16::from_le_bytes([f.data()[0], f.data()[1]]))
        .collect();
    assert_eq!(bus_a, vec![cw::DISABLE_VOLTAGE; 10]);
    for st in sim.statuses.iter().filter(|st| st.sync_at > t) {
        assert_eq!(
            (st.session_id, st.command_seq),
            (0, -1),
            "no session, no last seq"
        );
        // Bus b sends no RPDO while it boots: only bus a's joints have a torque this cycle.
        assert_eq!(st.tau_commanded[..2], [0.0; 2], "{st:?}");
    }
    assert_eq!(sim.bridge.counters().arms_refused, 1);
    // Every drive back: a new ARM holds zero torque until its first command, whatever the
    // last session commanded.
    sim.joints[2].drive.set_silent(false);
    sim.run_ms(300);
    sim.bridge
        .handle_operator(sim.now, Operator::FaultReset)
        .unwrap();
    sim.bridge.start(sim.now);
    sim.run_ms(20);
    assert!(sim.bridge.all_operational(), "{:?}", sim.events);
    let t = sim.now;
    sim.arm_only();
    sim.run_ms(20);
    assert!(rpdos_since(&sim, t).iter().all(|&(_, tq)| tq == 0));
    assert!(
        all_states(&sim).iter().all(|&s| s == State::SwitchedOn),
        "{:?}",
        all_states(&sim)
    );
}
