//! A DriveMaster and three VirtualDrives on the in-memory bus under simulated time.

mod common;

use canopen::cia301::{
    AbortCode, Address, Expedited, Nmt, NmtCommand, NmtState, SdoRequest, SdoResponse, emcy_code,
};
use canopen::cia402::State;
use canopen::drive::{Corruption, DriveEvent};
use canopen::master::{ArmError, CommandError, ConfigFailure, MasterEvent, Phase, StopCause};
use canopen::sdo::{SdoClient, SdoOutcome};
use canopen::{Frame, Instant};
use common::*;

fn a(index: u16, sub: u8) -> Address {
    Address { index, sub }
}

fn od_value(sim: &Sim, drive: usize, index: u16, sub: u8) -> i64 {
    let od = sim.drives[drive].od();
    od.get(od.slot(index, sub).unwrap())
}

fn state_changes(events: &[MasterEvent], n: u8) -> Vec<Option<State>> {
    events
        .iter()
        .filter_map(|e| match e {
            MasterEvent::StateChanged { node, to, .. } if node.get() == n => Some(*to),
            _ => None,
        })
        .collect()
}

#[test]
fn boot_configures_every_drive_by_sdo_and_starts_them() {
    let mut sim = Sim::new(3);
    sim.boot();
    let ev = sim.take_events();
    let count = |f: &dyn Fn(&MasterEvent) -> bool| ev.iter().filter(|e| f(e)).count();
    assert_eq!(count(&|e| matches!(e, MasterEvent::BootUp { .. })), 3);
    assert_eq!(count(&|e| matches!(e, MasterEvent::Configured { .. })), 3);
    assert_eq!(count(&|e| matches!(e, MasterEvent::AllOperational)), 1);
    assert!(sim.master.all_operational());
    for i in 0..3 {
        assert_eq!(sim.drives[i].nmt_state(), Some(NmtState::Operational));
        assert_eq!(od_value(&sim, i, 0x6060, 0), 10);
        assert_eq!(od_value(&sim, i, 0x6061, 0), 10);
        assert_eq!(od_value(&sim, i, 0x6072, 0), MAX_PERMILLE as i64);
        assert_eq!(od_value(&sim, i, 0x1006, 0), 1000);
        assert_eq!(od_value(&sim, i, 0x1017, 0), 100);
        assert_eq!(od_value(&sim, i, 0x1A00, 0), 3);
        assert_eq!(od_value(&sim, i, 0x1A00, 3), 0x6064_0020);
        assert_eq!(od_value(&sim, i, 0x1800, 2), 1);
    }
    // Boot-up messages (0x70n, 00) come before any SDO; NMT start comes last.
    let ids: Vec<u16> = sim.log.iter().map(|(_, f)| f.id()).collect();
    let first_sdo = ids
        .iter()
        .position(|&i| (0x601..=0x603).contains(&i))
        .unwrap();
    let bootups = sim.log[..first_sdo]
        .iter()
        .filter(|(_, f)| f.id() == 0x701 && f.data() == [0])
        .count();
    assert_eq!(
        bootups, 2,
        "power-on boot-up and the one after NMT reset node"
    );
    let start = sim
        .log
        .iter()
        .rposition(|(_, f)| f.id() == 0 && f.data()[0] == 1);
    assert!(start.unwrap() > first_sdo);
    // Cycles produce RPDO1 x3 then SYNC, answered by TPDO1 x3 of 8 bytes.
    sim.log.clear();
    sim.run_ms(1);
    let frames: Vec<(u16, usize)> = sim.log.iter().map(|(_, f)| (f.id(), f.len())).collect();
    assert_eq!(
        frames,
        vec![
            (0x201, 4),
            (0x202, 4),
            (0x203, 4),
            (0x080, 0),
            (0x181, 8),
            (0x182, 8),
            (0x183, 8)
        ]
    );
}

#[test]
fn arming_walks_each_statusword_transition_and_nothing_moves_before() {
    let mut sim = Sim::new(3);
    sim.boot();
    sim.run_ms(20);
    // Not armed: controlword 0 (disable voltage), drives stay Switch On Disabled.
    for i in 0..3 {
        assert_eq!(sim.drives[i].state(), State::SwitchOnDisabled);
        assert_eq!(sim.drives[i].statusword(), 0x0250);
    }
    sim.master.set_torque(0, 1.0).unwrap();
    sim.run_ms(3);
    assert_eq!(
        sim.drives[0].applied_torque_permille(),
        0,
        "no torque before arming"
    );
    sim.take_events();
    sim.master.arm().unwrap();
    let mut statuswords = vec![];
    for _ in 0..4 {
        sim.run_ms(1);
        statuswords.push(sim.drives[1].statusword());
    }
    assert_eq!(statuswords, vec![0x0231, 0x0233, 0x0237, 0x0237]);
    let ev = sim.take_events();
    for n in 1..=3 {
        assert_eq!(
            state_changes(&ev, n),
            vec![
                Some(State::ReadyToSwitchOn),
                Some(State::SwitchedOn),
                Some(State::OperationEnabled)
            ]
        );
    }
    // Disarm: disable voltage -> Switch On Disabled, torque zero.
    sim.master.disarm();
    sim.run_ms(2);
    assert_eq!(sim.drives[0].state(), State::SwitchOnDisabled);
    assert_eq!(sim.drives[0].applied_torque_permille(), 0);
}

#[test]
fn torque_scaling_sign_and_clamp_end_to_end() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    // Rated 2 Nm, max 1500 per mille: 1 Nm -> 500, -0.5 Nm -> -250, 10 Nm -> 1500 (3 Nm).
    assert!(!sim.master.set_torque(0, 1.0).unwrap().clamped);
    assert_eq!(sim.master.set_torque(1, -0.5).unwrap().permille, -250);
    let o = sim.master.set_torque(2, 10.0).unwrap();
    assert!(o.clamped && o.permille == 1500);
    sim.log.clear();
    sim.run_ms(1);
    let got: Vec<i16> = sim
        .drives
        .iter()
        .map(|d| d.applied_torque_permille())
        .collect();
    assert_eq!(got, vec![500, -250, 1500]);
    let nm: Vec<f64> = sim.drives.iter().map(|d| d.applied_torque_nm()).collect();
    assert_eq!(nm, vec![1.0, -0.5, 3.0]);
    // On the wire: RPDO1 of node 2 = 0F 00 06 FF.
    let rpdo2 = sim.log.iter().find(|(_, f)| f.id() == 0x202).unwrap().1;
    assert_eq!(rpdo2.data(), &[0x0F, 0x00, 0x06, 0xFF]);
    // Feedback: the TPDO carries the plant's encoder counts and the applied torque.
    sim.take_events();
    sim.run_ms(50);
    let fb = sim
        .take_events()
        .into_iter()
        .rev()
        .find_map(|e| match e {
            MasterEvent::Feedback(f) if f.drive == 1 => Some(f),
            _ => None,
        })
        .unwrap();
    assert_eq!(fb.torque_permille, -250);
    assert_eq!(fb.torque_nm, -0.5);
    let counts = od_value(&sim, 1, 0x6064, 0) as i32;
    assert_eq!(fb.position_counts, counts);
    assert!(
        counts < -10,
        "negative torque turns the joint negative: {counts}"
    );
    let expect_rad = sim.plants[1].q;
    assert!((fb.position_rad - expect_rad).abs() < std::f64::consts::TAU / 4096.0);
    // Non-finite: refused, reported, zero sent.
    assert_eq!(
        sim.master.set_torque(0, f64::NAN),
        Err(CommandError::NonFinite(0))
    );
    assert_eq!(
        sim.master.set_torque(7, 0.0),
        Err(CommandError::UnknownDrive(7))
    );
    sim.run_ms(1);
    assert_eq!(sim.drives[0].applied_torque_permille(), 0);
    let e = sim.master.errors(0).unwrap();
    assert_eq!((e.commands_rejected, e.commands_clamped), (1, 0));
    assert_eq!(sim.master.errors(2).unwrap().commands_clamped, 1);
    assert_eq!(sim.master.errors(0).unwrap().missed_feedback, 0);
}

#[test]
fn drive_clamps_by_its_own_max_torque() {
    let mut sim = Sim::new(1);
    sim.boot_and_arm();
    // Lower 0x6072 on the drive behind the master's back: the drive clamps at 300.
    let mut c = SdoClient::new(node(1), 10_000);
    let f = c
        .write(sim.now, a(0x6072, 0), Expedited::from_value(300, 2))
        .unwrap();
    sim.mport_send(f);
    sim.master.set_torque(0, -2.5).unwrap();
    sim.run_ms(1);
    assert_eq!(sim.drives[0].applied_torque_permille(), -300);
}

trait SendRaw {
    fn mport_send(&mut self, f: Frame);
}
impl SendRaw for Sim {
    fn mport_send(&mut self, f: Frame) {
        use canopen::bus::CanBus;
        let mut p = self.bus.attach();
        p.send(&f).unwrap();
        self.pump();
    }
}

#[test]
fn quick_stop_ramps_to_switch_on_disabled_and_needs_rearm() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    for i in 0..3 {
        sim.master.set_torque(i, 0.5).unwrap();
    }
    sim.run_ms(20);
    assert!(sim.plants[0].qd > 0.5);
    sim.take_events();
    sim.master.quick_stop();
    sim.run_ms(1);
    assert_eq!(sim.drives[0].state(), State::QuickStopActive);
    assert_eq!(sim.drives[0].statusword() & 0x6F, 0x07);
    assert_eq!(sim.drives[0].applied_torque_permille(), 0);
    // Option code 2: the stop completes at standstill (damping brings it there) or 200 ms.
    sim.run_ms(250);
    for d in &sim.drives {
        assert_eq!(d.state(), State::SwitchOnDisabled);
    }
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::SafetyStop {
        node: None,
        cause: StopCause::Commanded
    }));
    assert_eq!(
        state_changes(&ev, 1),
        vec![Some(State::QuickStopActive), Some(State::SwitchOnDisabled)]
    );
    // Stays stopped until armed again.
    sim.run_ms(10);
    assert_eq!(sim.drives[0].state(), State::SwitchOnDisabled);
    sim.master.arm().unwrap();
    sim.run_ms(4);
    assert!(sim.master.all_enabled());
    assert_eq!(sim.drives[2].applied_torque_permille(), 250);
}

#[test]
fn fault_sends_emcy_quick_stops_all_and_needs_reset_and_rearm() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    sim.take_events();
    let now = sim.now;
    sim.drives[1].raise_fault(now, 0x2310);
    assert_eq!(sim.drives[1].state(), State::FaultReactionActive);
    assert_eq!(sim.drives[1].statusword() & 0x4F, 0x0F);
    assert_eq!(sim.drives[1].applied_torque_permille(), 0);
    sim.pump();
    // The joint is at standstill, so the fault reaction ends at the next SYNC.
    sim.run_ms(1);
    assert_eq!(sim.drives[1].state(), State::Fault);
    assert_eq!(sim.drives[1].statusword() & 0x4F, 0x08);
    assert_eq!(od_value(&sim, 1, 0x603F, 0), 0x2310);
    assert_eq!(od_value(&sim, 1, 0x1001, 0), 0x01);
    let ev = sim.take_events();
    let emcy = ev
        .iter()
        .find_map(|e| match e {
            MasterEvent::Emergency(e) => Some(*e),
            _ => None,
        })
        .unwrap();
    assert_eq!(
        (emcy.node, emcy.error_code, emcy.error_register),
        (node(2), 0x2310, 0x01)
    );
    assert!(ev.contains(&MasterEvent::SafetyStop {
        node: Some(node(2)),
        cause: StopCause::Emergency(0x2310)
    }));
    // The other drives were quick-stopped and are now in Switch On Disabled.
    assert_eq!(sim.drives[0].state(), State::SwitchOnDisabled);
    assert_eq!(sim.drives[2].state(), State::SwitchOnDisabled);
    assert_eq!(sim.master.errors(1).unwrap().emergencies, 1);
    assert_eq!(sim.master.arm(), Err(ArmError::Faulted(2)));
    sim.master.fault_reset();
    sim.run_ms(2);
    assert_eq!(sim.drives[1].state(), State::SwitchOnDisabled);
    assert_eq!(od_value(&sim, 1, 0x603F, 0), 0);
    let ev = sim.take_events();
    assert!(ev.iter().any(|e| matches!(e,
        MasterEvent::Emergency(e) if e.error_code == 0 && e.node == node(2))));
    // Reset alone does not enable anything.
    sim.run_ms(5);
    assert!(
        sim.drives
            .iter()
            .all(|d| d.state() == State::SwitchOnDisabled)
    );
    sim.master.arm().unwrap();
    sim.run_ms(4);
    assert!(sim.master.all_enabled());
}

#[test]
fn fault_reaction_option_zero_goes_straight_to_fault() {
    let mut sim = Sim::new(1);
    sim.boot_and_arm();
    let mut c = SdoClient::new(node(1), 10_000);
    sim.mport_send(
        c.write(sim.now, a(0x605E, 0), Expedited::from_value(0, 2))
            .unwrap(),
    );
    let now = sim.now;
    sim.drives[0].raise_fault(now, 0x3210);
    assert_eq!(sim.drives[0].state(), State::Fault);
    assert_eq!(sim.drives[0].applied_torque_permille(), 0);
}

#[test]
fn heartbeat_loss_is_detected_and_stops_the_others() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    sim.run_ms(300);
    assert!(sim.heartbeat_count(3) >= 3, "a heartbeat each 100 ms");
    sim.take_events();
    sim.drives[2].set_silent(true);
    sim.run_ms(100);
    assert!(
        !sim.take_events()
            .iter()
            .any(|e| matches!(e, MasterEvent::HeartbeatLost { .. }))
    );
    sim.run_ms(200);
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::HeartbeatLost { node: node(3) }));
    assert!(ev.contains(&MasterEvent::SafetyStop {
        node: Some(node(3)),
        cause: StopCause::HeartbeatLost
    }));
    assert_eq!(sim.master.errors(2).unwrap().heartbeat_losses, 1);
    assert!(sim.master.errors(2).unwrap().missed_feedback >= 299);
    assert_eq!(sim.drives[0].state(), State::SwitchOnDisabled);
    assert_eq!(sim.master.arm(), Err(ArmError::HeartbeatLost(3)));
    sim.drives[2].set_silent(false);
    sim.run_ms(150);
    assert!(
        sim.take_events()
            .contains(&MasterEvent::HeartbeatRestored { node: node(3) })
    );
}

trait Heartbeats {
    fn heartbeat_count(&self, n: u16) -> usize;
}
impl Heartbeats for Sim {
    fn heartbeat_count(&self, n: u16) -> usize {
        self.log
            .iter()
            .filter(|(_, f)| f.id() == 0x700 + n && f.data() == [5])
            .count()
    }
}

#[test]
fn sync_loss_faults_the_drives_with_emcy() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    sim.take_events();
    sim.drive_events.clear();
    let last_sync = sim.now;
    sim.cycling = false;
    sim.run_ms(2);
    assert_eq!(
        sim.drives[0].state(),
        State::OperationEnabled,
        "2 ms is not yet a loss"
    );
    sim.run_ms(2);
    for (i, d) in sim.drives.iter().enumerate() {
        assert!(
            matches!(d.state(), State::FaultReactionActive | State::Fault),
            "{i}"
        );
        assert_eq!(d.applied_torque_permille(), 0);
    }
    assert!(sim.drive_events.contains(&(0, DriveEvent::SyncLost)));
    // Detected exactly 3 cycle periods after the last SYNC.
    let emcy_at = sim
        .log
        .iter()
        .find(|(_, f)| f.id() == 0x081)
        .map(|(t, f)| (*t, f.data()[0..2].to_vec()))
        .unwrap();
    assert_eq!(emcy_at.0.micros_since(last_sync), 3000);
    assert_eq!(emcy_at.1, emcy_code::SYNC_LOSS.to_le_bytes());
    let ev = sim.take_events();
    assert!(ev.iter().any(|e| matches!(
        e,
        MasterEvent::SafetyStop {
            cause: StopCause::Emergency(0x8700),
            ..
        }
    )));
}

#[test]
fn sdo_abort_codes_for_bad_requests() {
    let mut sim = Sim::new(3);
    sim.boot();
    sim.run_ms(2);
    // Answer of node 2 to one request frame.
    fn ask(sim: &mut Sim, f: Frame) -> SdoResponse {
        sim.mport_send(f);
        let resp = sim
            .log
            .iter()
            .rev()
            .find(|(_, f)| f.id() == 0x582)
            .unwrap()
            .1;
        SdoResponse::decode(&resp).unwrap().1
    }
    let w = |v, n| Expedited::from_value(v, n);
    let down = |addr, data| SdoRequest::Download { addr, data }.encode(node(2));
    let up = |addr| SdoRequest::Upload { addr }.encode(node(2));
    let cases: Vec<(Frame, AbortCode)> = vec![
        (up(a(0x2000, 0)), AbortCode::NO_OBJECT),
        (up(a(0x6040, 5)), AbortCode::NO_SUBINDEX),
        (down(a(0x6041, 0), w(1, 2)), AbortCode::READ_ONLY),
        (down(a(0x6076, 0), w(1, 4)), AbortCode::READ_ONLY),
        (down(a(0x6060, 0), w(3, 1)), AbortCode::INVALID_VALUE),
        (down(a(0x6072, 0), w(5000, 2)), AbortCode::TOO_HIGH),
        (down(a(0x605E, 0), w(0xFFFF, 2)), AbortCode::TOO_LOW),
        (down(a(0x6072, 0), w(100, 4)), AbortCode::LENGTH),
        (down(a(0x1A00, 0), w(0, 1)), AbortCode::DEVICE_STATE),
    ];
    for (f, code) in cases {
        let addr = a(u16::from_le_bytes([f.data()[1], f.data()[2]]), f.data()[3]);
        assert_eq!(
            ask(&mut sim, f),
            SdoResponse::Abort { addr, code },
            "{addr:?}"
        );
    }
    // Raw command specifiers: 7 is unknown, 0 (download segment) has no transfer to toggle.
    for (ccs, code) in [(7u8, AbortCode::COMMAND), (0, AbortCode::TOGGLE)] {
        let raw = Frame::new(0x602, &[ccs << 5, 0x40, 0x60, 0, 0, 0, 0, 0]).unwrap();
        sim.mport_send(raw);
        let resp = sim
            .log
            .iter()
            .rev()
            .find(|(_, f)| f.id() == 0x582)
            .unwrap()
            .1;
        assert_eq!(
            SdoResponse::decode(&resp).unwrap().1,
            SdoResponse::Abort {
                addr: a(0x6040, 0),
                code
            }
        );
    }
    // A good write and read through the client.
    let mut c = SdoClient::new(node(2), 10_000);
    let f = c.write(sim.now, a(0x605A, 0), w(6, 2)).unwrap();
    let r = ask(&mut sim, f);
    assert_eq!(
        c.handle_response(&r),
        Some(SdoOutcome::Written { addr: a(0x605A, 0) })
    );
    assert_eq!(od_value(&sim, 1, 0x605A, 0), 6);
    let f = c.read(sim.now, a(0x6076, 0)).unwrap();
    let r = ask(&mut sim, f);
    match c.handle_response(&r) {
        Some(SdoOutcome::Read { data, .. }) => assert_eq!(data.value(), RATED_MNM),
        o => panic!("{o:?}"),
    }
    // Client timeout when the server is silent: abort 0x05040000 goes out.
    sim.drives[1].set_silent(true);
    let f = c.read(sim.now, a(0x6041, 0)).unwrap();
    sim.mport_send(f);
    assert!(c.handle_timeout(sim.now.add_micros(9_999)).is_none());
    let (abort, out) = c.handle_timeout(sim.now.add_micros(10_000)).unwrap();
    assert_eq!(out, SdoOutcome::TimedOut { addr: a(0x6041, 0) });
    assert_eq!(
        SdoRequest::decode(&abort).unwrap().1,
        SdoRequest::Abort {
            addr: a(0x6041, 0),
            code: AbortCode::TIMEOUT
        }
    );
}

#[test]
fn rated_torque_mismatch_and_boot_timeout_fail_configuration() {
    let mut sim = Sim::with(
        2,
        |_| {},
        |d| {
            if d.node_id.get() == 2 {
                d.rated_torque_mnm = 2500;
            }
        },
    );
    sim.boot();
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::ConfigFailed {
        node: node(2),
        why: ConfigFailure::RatedTorqueMismatch {
            expected_mnm: 2000,
            drive_mnm: 2500
        }
    }));
    assert_eq!(sim.master.phase(1), Some(Phase::Failed));
    assert!(!sim.master.all_operational());
    assert!(
        sim.drives
            .iter()
            .all(|d| d.nmt_state() == Some(NmtState::PreOperational))
    );
    assert_eq!(sim.master.arm(), Err(ArmError::NotOperational(1)));

    let mut sim = Sim::new(2);
    sim.drives[1].set_silent(true);
    sim.boot();
    sim.run_ms(1001);
    assert!(sim.take_events().contains(&MasterEvent::ConfigFailed {
        node: node(2),
        why: ConfigFailure::BootTimeout
    }));
}

#[test]
fn unexpected_reboot_trips_the_safety_latch() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    sim.take_events();
    sim.mport_send(
        Nmt {
            command: NmtCommand::ResetNode,
            target: 1,
        }
        .encode(),
    );
    sim.run_ms(1);
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::SafetyStop {
        node: Some(node(1)),
        cause: StopCause::UnexpectedNmtState(NmtState::BootUp)
    }));
    assert_eq!(sim.drives[0].applied_torque_permille(), 0);
    // The others got quick stop; at standstill it completes in the same SYNC.
    assert_eq!(sim.drives[1].state(), State::SwitchOnDisabled);
    assert!(!sim.master.is_armed());
}

#[test]
fn injected_drops_delays_and_corruption_are_counted() {
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    let base = sim.master.errors(0).unwrap();
    // Heartbeats could be among dropped frames; drop exactly 5 cycles of TPDOs.
    sim.drives[0].inject_drop_tx(5);
    sim.run_ms(5);
    sim.run_ms(2);
    let e = sim.master.errors(0).unwrap();
    assert_eq!(e.missed_feedback - base.missed_feedback, 5);
    sim.drives[1].inject_corrupt_tx(2, Corruption::Truncate);
    sim.run_ms(3);
    let e = sim.master.errors(1).unwrap();
    assert_eq!((e.bad_frames, e.missed_feedback), (2, 2));
    // A 300 us delay still lands inside the cycle: nothing missed.
    sim.drives[2].inject_delay_tx(300);
    sim.run_ms(10);
    assert_eq!(sim.master.errors(2).unwrap().missed_feedback, 0);
    let late = sim
        .log
        .iter()
        .filter(|(t, f)| f.id() == 0x183 && t.as_micros() % 1000 == 300);
    assert!(late.count() >= 9);
    // A 1.5 ms delay misses every cycle but keeps feedback flowing.
    sim.drives[2].inject_delay_tx(1500);
    sim.run_ms(10);
    assert!(sim.master.errors(2).unwrap().missed_feedback >= 1);
    let st = sim.drives[0].stats();
    assert_eq!(st.tx_injected_drops, 5);
}

#[test]
fn can_fd_layout_carries_velocity() {
    let mut sim = Sim::with(3, |m| m.fd = Some(true), |d| d.fd = Some(true));
    sim.boot_and_arm();
    sim.master.set_torque(0, 0.4).unwrap();
    sim.run_ms(30);
    sim.log.clear();
    sim.take_events();
    sim.run_ms(1);
    let tpdo = sim.log.iter().find(|(_, f)| f.id() == 0x181).unwrap().1;
    assert!(tpdo.is_fd() && tpdo.brs());
    assert_eq!(tpdo.len(), 12);
    let rpdo = sim.log.iter().find(|(_, f)| f.id() == 0x201).unwrap().1;
    assert!(rpdo.is_fd() && rpdo.len() == 4);
    let fb = sim
        .take_events()
        .into_iter()
        .find_map(|e| match e {
            MasterEvent::Feedback(f) if f.drive == 0 => Some(f),
            _ => None,
        })
        .unwrap();
    let v = od_value(&sim, 0, 0x606C, 0) as i32;
    assert_eq!(fb.velocity_counts_per_s, Some(v));
    assert!(v > 100, "{v}");
}

#[test]
fn stopped_drive_ignores_sdo_and_pdo_but_keeps_heartbeat() {
    let mut sim = Sim::new(1);
    sim.boot();
    sim.run_ms(2);
    sim.mport_send(
        Nmt {
            command: NmtCommand::Stop,
            target: 1,
        }
        .encode(),
    );
    assert_eq!(sim.drives[0].nmt_state(), Some(NmtState::Stopped));
    let before = sim.log.len();
    let mut c = SdoClient::new(node(1), 10_000);
    sim.mport_send(c.read(sim.now, a(0x6041, 0)).unwrap());
    assert!(!sim.log[before..].iter().any(|(_, f)| f.id() == 0x581));
    sim.run_ms(5);
    assert!(
        !sim.log[before..].iter().any(|(_, f)| f.id() == 0x181),
        "no TPDO when stopped"
    );
    sim.run_ms(200);
    assert!(
        sim.log[before..]
            .iter()
            .any(|(_, f)| f.id() == 0x701 && f.data() == [4])
    );
    let _ = Instant::ZERO;
}

#[test]
fn error_frame_trips_and_bus_layout_is_checked() {
    use canopen::busload::{Bitrate, BusLoadError, DEFAULT_CEILING};
    let mut sim = Sim::new(3);
    sim.boot_and_arm();
    sim.take_events();
    // SocketCAN error class "bus-off" is 0x040.
    sim.master
        .handle_frame(sim.now, &Frame::error(0x040, &[0; 8]));
    sim.pump();
    assert!(sim.take_events().contains(&MasterEvent::SafetyStop {
        node: None,
        cause: StopCause::BusError(0x040)
    }));
    assert_eq!(sim.master.bus_errors(), 1);
    sim.run_ms(1);
    assert!(sim.drives.iter().all(|d| d.applied_torque_permille() == 0));
    // Three drives at 1 kHz on 1 Mbit/s classic: 74.7 % worst case, accepted at 80 %.
    let load = sim
        .master
        .bus_layout(Bitrate::CLASSIC_1M)
        .check(DEFAULT_CEILING)
        .unwrap();
    assert!((load - 0.74695).abs() < 1e-9);
    // Six drives on one classic bus: refused.
    let six = Sim::new(6);
    assert!(matches!(
        six.master
            .bus_layout(Bitrate::CLASSIC_1M)
            .check(DEFAULT_CEILING),
        Err(BusLoadError::AboveCeiling { .. })
    ));
    // The same six on CAN FD 1/5 Mbit/s with BRS fit: per 1 ms, SYNC 55 us + 6 x (RPDO
    // 33 + 74/5 us + TPDO 33 + 114/5 us) = 676.6 us, plus heartbeats 6 x 10/s x 65 us.
    let fd = six
        .master
        .bus_layout(Bitrate::FD_1M_5M)
        .check(DEFAULT_CEILING)
        .unwrap();
    assert!((fd - (0.6766 + 0.0039)).abs() < 1e-9, "{fd}");
}

#[test]
fn master_config_errors_name_the_field() {
    use canopen::master::{DriveMaster, DriveSetup, MasterConfig};
    let setup = |n| DriveSetup {
        node: node(n),
        rated_torque_mnm: 1000,
        max_torque_permille: 1000,
        counts_per_rev: 4096,
    };
    let err = |cfg: MasterConfig| DriveMaster::new(cfg).err().unwrap().to_string();
    assert!(err(MasterConfig::new(vec![])).contains("`drives`"));
    let e = err(MasterConfig::new(vec![setup(1), setup(2), setup(1)]));
    assert!(
        e.contains("drive 2 (node 1)") && e.contains("used twice"),
        "{e}"
    );
    let mut c = MasterConfig::new(vec![setup(1)]);
    c.heartbeat_timeout_us = 100_000;
    assert!(err(c).contains("heartbeat_timeout_us"));
    let mut c = MasterConfig::new(vec![setup(1)]);
    c.cycle_us = 0;
    assert!(err(c).contains("cycle_us"));
    let mut bad = setup(3);
    bad.counts_per_rev = 0;
    assert!(err(MasterConfig::new(vec![bad])).contains("counts_per_rev"));
    let mut bad = setup(3);
    bad.rated_torque_mnm = 0;
    assert!(err(MasterConfig::new(vec![bad])).contains("rated_torque_mnm"));
}

#[test]
fn sync_counter_echo_tells_a_steady_delay_from_fresh_feedback() {
    let mut sim = Sim::with(2, |m| m.sync_counter = Some(8), |_| {});
    sim.boot_and_arm();
    sim.log.clear();
    sim.run_ms(10);
    // SYNC carries 1..=8 and wraps; each TPDO echoes the preceding SYNC's counter mod 4.
    let mut last = None;
    let mut syncs = 0;
    for (_, f) in &sim.log {
        if f.id() == 0x080 {
            assert_eq!(f.len(), 1);
            let c = f.data()[0];
            if let Some(p) = last {
                assert_eq!(c, p % 8 + 1, "counter after {p}");
            }
            assert!((1..=8).contains(&c));
            last = Some(c);
            syncs += 1;
        } else if f.id() == 0x181 || f.id() == 0x182 {
            let sw = u16::from_le_bytes([f.data()[0], f.data()[1]]);
            assert_eq!((sw >> 14) as u8, last.unwrap() & 3, "statusword {sw:04X}");
            assert_eq!(sw & 0x6F, 0x27, "still Operation Enabled");
        }
    }
    assert_eq!(syncs, 10);
    let base: Vec<_> = (0..2).map(|i| sim.master.errors(i).unwrap()).collect();
    assert_eq!((base[0].stale_feedback, base[1].stale_feedback), (0, 0));
    // A steady 1.5 ms delay on drive 2: every TPDO answers the SYNC before the last one.
    sim.drives[1].inject_delay_tx(1500);
    sim.take_events();
    sim.run_ms(20);
    let e0 = sim.master.errors(0).unwrap();
    let e1 = sim.master.errors(1).unwrap();
    assert_eq!(e0.missed_feedback, base[0].missed_feedback);
    assert_eq!(e0.stale_feedback, 0);
    // The SYNC at +1 ms is the first delayed one: the cycles at +2..=+20 ms close without
    // its answer, and the answers released at +2.5..=+19.5 ms are stale.
    assert_eq!(e1.missed_feedback - base[1].missed_feedback, 19, "{e1:?}");
    assert_eq!(e1.stale_feedback, 18, "{e1:?}");
    let fb: Vec<_> = sim
        .take_events()
        .into_iter()
        .filter_map(|e| match e {
            MasterEvent::Feedback(f) if f.drive == 1 => Some(f),
            _ => None,
        })
        .collect();
    assert_eq!(fb.len(), 18);
    for f in &fb {
        // `sync_at` is the SYNC the TPDO answers, so the round trip is the real 1.5 ms.
        assert!(f.stale, "{f:?}");
        assert_eq!(f.at.micros_since(f.sync_at), 1500, "{f:?}");
        assert!(f.sync_echo.is_some());
    }
    // The delay ends: fresh again (the last delayed TPDO is still stale).
    sim.drives[1].inject_delay_tx(0);
    sim.run_ms(3);
    let before = sim.master.errors(1).unwrap();
    sim.run_ms(10);
    let after = sim.master.errors(1).unwrap();
    assert_eq!(after.missed_feedback, before.missed_feedback);
    assert_eq!(after.stale_feedback, before.stale_feedback);

    // Without the counter the same steady delay shows only at its onset.
    let mut sim = Sim::new(2);
    sim.boot_and_arm();
    let base = sim.master.errors(1).unwrap();
    sim.drives[1].inject_delay_tx(1500);
    sim.run_ms(20);
    let e = sim.master.errors(1).unwrap();
    assert!(e.missed_feedback - base.missed_feedback <= 2, "{e:?}");
    assert_eq!(e.stale_feedback, 0);
    assert!(sim.log.iter().any(|(_, f)| f.id() == 0x080 && f.is_empty()));
}

#[test]
fn sync_counter_overflow_must_be_a_multiple_of_four() {
    use canopen::master::{DriveMaster, DriveSetup, MasterConfig};
    let setup = DriveSetup {
        node: node(1),
        rated_torque_mnm: RATED_MNM,
        max_torque_permille: MAX_PERMILLE,
        counts_per_rev: COUNTS_PER_REV,
    };
    for (o, ok) in [(4, true), (240, true), (0, false), (6, false), (244, false)] {
        let mut c = MasterConfig::new(vec![setup]);
        c.sync_counter = Some(o);
        match DriveMaster::new(c) {
            Ok(_) => assert!(ok, "{o} accepted"),
            Err(e) => {
                assert!(!ok, "{o}: {e}");
                assert!(e.to_string().contains("sync_counter"), "{e}");
            }
        }
    }
}
