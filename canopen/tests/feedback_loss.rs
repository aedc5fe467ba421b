//! The feedback-loss watchdog (`MasterConfig::feedback_loss_cycles`): a drive that keeps its
//! heartbeat but stops answering SYNC with its TPDO is a safety stop after N cycles in a row,
//! under simulated time on the in-memory bus.

mod common;

use canopen::Instant;
use canopen::cia402::{State, cw};
use canopen::master::{ArmError, MasterEvent, StopCause};
use common::*;

const N: u32 = 10;

fn sim_with_limit(drives: usize, limit: u32) -> Sim {
    Sim::with(drives, |m| m.feedback_loss_cycles = limit, |_| {})
}

/// Three drives, limit N, armed with 0.5 Nm on each and 20 ms run, events taken.
fn armed_with_torque() -> Sim {
    let mut sim = sim_with_limit(3, N);
    sim.boot_and_arm();
    for i in 0..3 {
        sim.master.set_torque(i, 0.5).unwrap();
    }
    sim.run_ms(20);
    sim.take_events();
    sim
}

/// Controlword of the RPDO1 to `node` sent at `at`.
fn controlword_at(sim: &Sim, node: u16, at: Instant) -> Option<u16> {
    sim.log.iter().find_map(|(t, f)| {
        (*t == at && f.id() == 0x200 + node).then(|| u16::from_le_bytes([f.data()[0], f.data()[1]]))
    })
}

fn stops(ev: &[MasterEvent]) -> Vec<(Option<u8>, StopCause)> {
    ev.iter()
        .filter_map(|e| match e {
            MasterEvent::SafetyStop { node, cause } => Some((node.map(|n| n.get()), *cause)),
            _ => None,
        })
        .collect()
}

#[test]
fn dropped_tpdos_trip_at_the_nth_missed_cycle_then_reset_and_rearm_work() {
    let mut sim = armed_with_torque();
    let base = sim.master.errors(1).unwrap();
    // Drive 2 keeps its heartbeat and SDO server but sends no TPDO from the next SYNC on.
    sim.drives[1].inject_drop_tpdo(u32::MAX);
    let t0 = sim.now;
    sim.run_ms(N);
    // SYNCs at t0 + 1..=N ms went unanswered; the cycle at t0 + N ms still enables.
    assert!(stops(&sim.take_events()).is_empty());
    assert_eq!(
        sim.master.errors(1).unwrap().missed_feedback - base.missed_feedback,
        N as u64 - 1,
        "the N-th miss is counted when the next cycle closes it"
    );
    for n in 1..=3 {
        let at = t0.add_micros(N as u64 * 1000);
        assert_eq!(
            controlword_at(&sim, n, at),
            Some(cw::ENABLE_OPERATION),
            "node {n}"
        );
    }
    sim.run_ms(1);
    // Cycle N + 1 closes the N-th unanswered SYNC: every drive's RPDO carries quick stop.
    let at = t0.add_micros((N as u64 + 1) * 1000);
    for n in 1..=3 {
        assert_eq!(
            controlword_at(&sim, n, at),
            Some(cw::QUICK_STOP),
            "node {n}"
        );
    }
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::FeedbackLost { node: node(2) }));
    assert_eq!(stops(&ev), vec![(Some(2), StopCause::FeedbackLost)]);
    assert!(
        !ev.iter()
            .any(|e| matches!(e, MasterEvent::HeartbeatLost { .. }))
    );
    let e = sim.master.errors(1).unwrap();
    assert_eq!(e.missed_feedback - base.missed_feedback, N as u64);
    assert_eq!((e.feedback_losses, e.heartbeat_losses), (1, 0));
    assert!(!sim.master.is_armed() && sim.master.is_quick_stopped());
    assert_eq!(sim.drives[0].state(), State::QuickStopActive);
    assert_eq!(sim.drives[0].applied_torque_permille(), 0);
    // Still dead: one event per loss, and arming is refused.
    sim.run_ms(50);
    let ev = sim.take_events();
    assert!(!ev.iter().any(|e| matches!(
        e,
        MasterEvent::FeedbackLost { .. } | MasterEvent::SafetyStop { .. }
    )));
    assert_eq!(sim.master.arm(), Err(ArmError::FeedbackLost(2)));
    // The PDO path comes back: reported, but nothing re-enables itself.
    sim.drives[1].inject_drop_tpdo(0);
    sim.run_ms(300);
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::FeedbackRestored { node: node(2) }));
    assert!(
        sim.drives
            .iter()
            .all(|d| d.state() == State::SwitchOnDisabled)
    );
    assert!(sim.drives.iter().all(|d| d.applied_torque_permille() == 0));
    sim.master.fault_reset();
    sim.master.arm().unwrap();
    sim.run_ms(5);
    assert!(sim.master.all_enabled());
    assert_eq!(sim.drives[1].applied_torque_permille(), 250);
    // A second loss trips again.
    sim.drives[1].inject_drop_tpdo(u32::MAX);
    sim.run_ms(N + 1);
    assert_eq!(
        stops(&sim.take_events()),
        vec![(Some(2), StopCause::FeedbackLost)]
    );
    assert_eq!(sim.master.errors(1).unwrap().feedback_losses, 2);
}

#[test]
fn n_minus_one_misses_then_a_fresh_tpdo_do_not_trip() {
    let mut sim = sim_with_limit(2, N);
    sim.boot_and_arm();
    sim.run_ms(10);
    sim.take_events();
    let base = sim.master.errors(0).unwrap();
    // Three runs of N - 1 lost TPDOs, each ended by one fresh TPDO.
    for _ in 0..3 {
        sim.drives[0].inject_drop_tpdo(N - 1);
        sim.run_ms(N + 1);
    }
    sim.run_ms(5);
    let ev = sim.take_events();
    assert!(stops(&ev).is_empty(), "{:?}", stops(&ev));
    assert!(
        !ev.iter()
            .any(|e| matches!(e, MasterEvent::FeedbackLost { .. }))
    );
    let e = sim.master.errors(0).unwrap();
    assert_eq!(e.missed_feedback - base.missed_feedback, 3 * (N as u64 - 1));
    assert_eq!(e.feedback_losses, 0);
    assert!(sim.master.is_armed() && sim.master.all_enabled());
    // One more lost TPDO in a run is the N-th.
    sim.drives[0].inject_drop_tpdo(N);
    sim.run_ms(N + 1);
    assert_eq!(
        stops(&sim.take_events()),
        vec![(Some(1), StopCause::FeedbackLost)]
    );
}

#[test]
fn boot_and_the_walk_to_operation_enabled_do_not_trip() {
    // The most sensitive setting: one missed cycle is a loss, once a drive has sent a TPDO.
    let mut sim = sim_with_limit(2, 1);
    // Drive 1 sends no TPDO for its first 5 SYNCs after NMT start.
    sim.drives[0].inject_drop_tpdo(5);
    sim.boot();
    sim.run_ms(10);
    assert!(sim.master.all_operational());
    assert!(stops(&sim.take_events()).is_empty());
    sim.master.arm().unwrap();
    sim.run_ms(6);
    assert!(sim.master.all_enabled());
    assert!(stops(&sim.take_events()).is_empty());
    // Its 5 missing answers were counted, but before its first TPDO they are no loss.
    assert_eq!(sim.master.errors(0).unwrap().missed_feedback, 5);
    sim.drives[0].inject_drop_tpdo(1);
    sim.run_ms(2);
    assert_eq!(
        stops(&sim.take_events()),
        vec![(Some(1), StopCause::FeedbackLost)]
    );
}

#[test]
fn a_silent_drive_is_lost_by_feedback_long_before_its_heartbeat() {
    let mut sim = armed_with_torque();
    sim.drives[2].set_silent(true);
    sim.run_ms(N + 1);
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::FeedbackLost { node: node(3) }));
    assert_eq!(stops(&ev), vec![(Some(3), StopCause::FeedbackLost)]);
    assert_eq!(sim.drives[0].state(), State::QuickStopActive);
    // The heartbeat timeout (250 ms) still reports the loss later, without a second stop.
    sim.run_ms(300);
    let ev = sim.take_events();
    assert!(ev.contains(&MasterEvent::HeartbeatLost { node: node(3) }));
    assert!(stops(&ev).is_empty());
}

#[test]
fn a_steady_delay_seen_through_the_sync_counter_is_a_loss() {
    // With the SYNC counter every answer of a 1.5 ms delayed drive is stale, never fresh.
    let mut sim = Sim::with(
        2,
        |m| {
            m.sync_counter = Some(8);
            m.feedback_loss_cycles = N;
        },
        |_| {},
    );
    sim.boot_and_arm();
    sim.take_events();
    sim.drives[1].inject_delay_tx(1500);
    let t0 = sim.now;
    sim.run_ms(N + 1);
    let ev = sim.take_events();
    assert_eq!(stops(&ev), vec![(Some(2), StopCause::FeedbackLost)]);
    let at = t0.add_micros((N as u64 + 1) * 1000);
    assert_eq!(controlword_at(&sim, 1, at), Some(cw::QUICK_STOP));
    let before = t0.add_micros(N as u64 * 1000);
    assert_eq!(controlword_at(&sim, 1, before), Some(cw::ENABLE_OPERATION));
    assert_eq!(sim.master.errors(1).unwrap().stale_feedback, N as u64 - 1);
}

#[test]
fn off_when_zero_as_in_master_config_new() {
    let mut sim = Sim::new(2);
    assert_eq!(sim.master.config().feedback_loss_cycles, 0);
    sim.boot_and_arm();
    sim.drives[1].inject_drop_tpdo(u32::MAX);
    sim.run_ms(200);
    assert!(stops(&sim.take_events()).is_empty());
    assert!(sim.master.errors(1).unwrap().missed_feedback >= 199);
}
