//! The plant node and a PD controller written here talk over liblcm's in-process `memq://`
//! provider: the LCM plumbing, the units (motor-side rad and Nm), lockstep repeatability, the
//! command timeout and bad-command handling.

use std::path::Path;

use crossbeam_channel::Receiver;
use lcm::Lcm;
use lcmtypes::Message;
use lcmtypes::channels::{HIL_CAMERA, HIL_JOINT_COMMAND, HIL_JOINT_STATUS, HIL_TARGET_TRUTH};
use lcmtypes::hil::{CameraMeasurement, JointCommand, JointStatus, TargetTruth};
use sim_plant::edge::PlantNode;
use sim_plant::scenario::Scenario;
use sim_plant::sim::{COMMAND_TIMEOUT_CODE, Operator, Simulation};

/// Motor-side setpoint of the planar arm [rad] (direct drive: motor = link).
const Q_SET: [f64; 2] = [0.9, 0.4];

fn planar_node(lcm: &mut Lcm) -> PlantNode {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/planar2dof_beacon.toml");
    let s = Scenario::load(&path).unwrap();
    let mut sim = Simulation::from_scenario(&s).unwrap();
    sim.operator(Operator::Arm);
    PlantNode::new(lcm, sim).unwrap()
}

fn listen<M: Message + Send + 'static>(lcm: &mut Lcm, channel: &str) -> Receiver<M> {
    let (tx, rx) = crossbeam_channel::unbounded();
    lcm.subscribe(channel, move |_, m: M| {
        let _ = tx.send(m);
    })
    .unwrap();
    rx
}

fn pump(lcm: &mut Lcm) {
    while lcm.handle_timeout(std::time::Duration::ZERO).unwrap() {}
}

/// PD in motor units, inside the 15 / 5 Nm limits of the planar drives.
fn pd(st: &JointStatus, seq: i64) -> JointCommand {
    let (kp, kd) = ([40.0, 15.0], [4.0, 1.2]);
    let tau = (0..2)
        .map(|i| kp[i] * (Q_SET[i] - st.q_motor[i]) - kd[i] * st.qd_motor[i])
        .collect::<Vec<_>>();
    JointCommand {
        utime: st.utime,
        seq,
        session_id: st.session_id,
        mode: JointCommand::TORQUE,
        num_joints: 2,
        tau_motor: tau,
    }
}

/// Runs `steps` lockstep cycles; returns every status message as encoded bytes.
fn lockstep_run(steps: usize) -> (Vec<Vec<u8>>, JointStatus, usize) {
    let mut lcm = Lcm::memq().unwrap();
    let mut node = planar_node(&mut lcm);
    let status = listen::<JointStatus>(&mut lcm, HIL_JOINT_STATUS);
    let camera = listen::<CameraMeasurement>(&mut lcm, HIL_CAMERA);
    let truth = listen::<TargetTruth>(&mut lcm, HIL_TARGET_TRUTH);
    node.publish(&mut lcm).unwrap();
    let (mut log, mut last, mut seq, mut frames) = (Vec::new(), None, 0, 0);
    for _ in 0..steps {
        pump(&mut lcm);
        for st in status.try_iter() {
            let mut buf = vec![0; st.encoded_len()];
            st.encode(&mut buf).unwrap();
            log.push(buf);
            lcm.publish(HIL_JOINT_COMMAND, &pd(&st, seq)).unwrap();
            seq += 1;
            last = Some(st);
        }
        frames += camera.try_iter().filter(|m| m.valid).count();
        truth.try_iter().for_each(drop);
        assert!(
            node.lockstep_poll(&mut lcm).unwrap(),
            "no step at seq {seq}"
        );
    }
    (log, last.unwrap(), frames)
}

#[test]
fn pd_over_lcm_reaches_setpoint_and_lockstep_repeats_bit_for_bit() {
    let (log_a, last, frames) = lockstep_run(1500);
    // 1.5 s: settled on the setpoint in motor radians despite the plant's friction.
    for (i, q_set) in Q_SET.iter().enumerate() {
        let e = (last.q_motor[i] - q_set).abs();
        assert!(
            e < 0.01,
            "joint {i}: q_motor {} vs {q_set}",
            last.q_motor[i]
        );
        assert!(last.qd_motor[i].abs() < 0.05);
        assert!(last.tau_commanded[i].abs() < 5.0);
    }
    // The controller saw statuses 0..=1499 (the last step's status is still in flight) and
    // the plant applied command k in the step that produced status k + 1.
    assert_eq!(last.seq, 1499);
    assert_eq!(last.command_seq, 1498);
    assert_eq!(last.utime, 1_499_000);
    // 30 Hz camera for 1.5 s, first one delivered at 33 ms: 44 frames of the beacon.
    assert!((43..=45).contains(&frames), "{frames} frames");

    let (log_b, _, _) = lockstep_run(1500);
    assert_eq!(log_a.len(), log_b.len());
    assert!(log_a == log_b, "two lockstep runs differ");
}

#[test]
fn stale_commands_give_zero_torque_and_are_reported() {
    let mut lcm = Lcm::memq().unwrap();
    let mut node = planar_node(&mut lcm);
    let status = listen::<JointStatus>(&mut lcm, HIL_JOINT_STATUS);
    // One good command, then silence: held for 5 ms, then zero torque with the timeout code.
    let cmd = JointCommand {
        seq: 0,
        session_id: node.sim().session_id(),
        mode: JointCommand::TORQUE,
        num_joints: 2,
        tau_motor: vec![1.0, -0.5],
        ..Default::default()
    };
    lcm.publish(HIL_JOINT_COMMAND, &cmd).unwrap();
    let mut seen = Vec::new();
    for _ in 0..10 {
        node.realtime_tick(&mut lcm).unwrap();
        pump(&mut lcm);
        seen.extend(status.try_iter());
    }
    assert_eq!(seen.len(), 10);
    // Received at t = 0: applied in the steps starting at 0..=5 ms, zero from 6 ms on.
    for st in &seen[..6] {
        assert_eq!(st.tau_commanded, vec![1.0, -0.5], "at {}", st.utime);
        assert_eq!(st.fault_code, vec![0, 0]);
    }
    for st in &seen[6..] {
        assert_eq!(st.tau_commanded, vec![0.0, 0.0], "at {}", st.utime);
        assert_eq!(st.fault_code, vec![COMMAND_TIMEOUT_CODE; 2]);
    }
    assert_eq!(node.sim().counters().timeouts, 1);
}

#[test]
fn bad_commands_are_rejected_counted_and_expire() {
    let mut lcm = Lcm::memq().unwrap();
    let mut node = planar_node(&mut lcm);
    let status = listen::<JointStatus>(&mut lcm, HIL_JOINT_STATUS);
    let session = node.sim().session_id();
    let good = JointCommand {
        seq: 0,
        session_id: session,
        mode: JointCommand::TORQUE,
        num_joints: 2,
        tau_motor: vec![2.0, 1.0],
        ..Default::default()
    };
    lcm.publish(HIL_JOINT_COMMAND, &good).unwrap();
    node.realtime_tick(&mut lcm).unwrap();
    let bad = [
        JointCommand {
            seq: 1,
            tau_motor: vec![f64::NAN, 0.0],
            ..good.clone()
        },
        JointCommand {
            seq: 2,
            num_joints: 3,
            tau_motor: vec![0.0; 3],
            ..good.clone()
        },
        JointCommand {
            seq: 3,
            tau_motor: vec![0.0, f64::INFINITY],
            ..good.clone()
        },
    ];
    for b in &bad {
        lcm.publish(HIL_JOINT_COMMAND, b).unwrap();
        node.realtime_tick(&mut lcm).unwrap();
    }
    // A command from another session is ignored, not applied.
    let foreign = JointCommand {
        seq: 4,
        session_id: session + 7,
        tau_motor: vec![-3.0, -3.0],
        ..good.clone()
    };
    lcm.publish(HIL_JOINT_COMMAND, &foreign).unwrap();
    for _ in 0..6 {
        node.realtime_tick(&mut lcm).unwrap();
    }
    pump(&mut lcm);
    let seen: Vec<_> = status.try_iter().collect();
    let c = node.sim().counters();
    assert_eq!((c.accepted, c.rejected, c.ignored), (1, 3, 1));
    // The good torque held through the bad ones (steps at 0..=5 ms) and then expired.
    assert_eq!(seen[4].tau_commanded, vec![2.0, 1.0]);
    assert_eq!(seen[5].tau_commanded, vec![2.0, 1.0]);
    assert_eq!(seen[6].tau_commanded, vec![0.0, 0.0]);
    assert_eq!(seen.last().unwrap().command_seq, 0);
}

#[test]
fn unarmed_plant_ignores_commands() {
    let mut lcm = Lcm::memq().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/planar2dof_beacon.toml");
    let sim = Simulation::from_scenario(&Scenario::load(&path).unwrap()).unwrap();
    let mut node = PlantNode::new(&mut lcm, sim).unwrap();
    let status = listen::<JointStatus>(&mut lcm, HIL_JOINT_STATUS);
    let cmd = JointCommand {
        mode: JointCommand::TORQUE,
        num_joints: 2,
        tau_motor: vec![5.0, 5.0],
        ..Default::default()
    };
    lcm.publish(HIL_JOINT_COMMAND, &cmd).unwrap();
    node.realtime_tick(&mut lcm).unwrap();
    pump(&mut lcm);
    let st = status.try_iter().last().unwrap();
    assert_eq!(st.session_id, 0);
    assert_eq!(st.drive_state, vec![JointStatus::READY; 2]);
    assert_eq!(st.tau_commanded, vec![0.0, 0.0]);
    assert_eq!(node.sim().counters().ignored, 1);
}

#[test]
fn lockstep_steps_once_per_next_seq_even_for_bad_commands() {
    let mut lcm = Lcm::memq().unwrap();
    let mut node = planar_node(&mut lcm);
    let status = listen::<JointStatus>(&mut lcm, HIL_JOINT_STATUS);
    let session = node.sim().session_id();
    let cmd = |seq: i64, tau: Vec<f64>| JointCommand {
        seq,
        session_id: session,
        mode: JointCommand::TORQUE,
        num_joints: tau.len() as i32,
        tau_motor: tau,
        ..Default::default()
    };
    // First command of the session sets the sequence; a malformed one still advances time
    // (with zero torque: nothing good has arrived yet) so a broken controller cannot stall us.
    lcm.publish(HIL_JOINT_COMMAND, &cmd(10, vec![f64::NAN, 0.0]))
        .unwrap();
    assert!(node.lockstep_poll(&mut lcm).unwrap());
    // Out of sequence: no step.
    lcm.publish(HIL_JOINT_COMMAND, &cmd(13, vec![1.0, 1.0]))
        .unwrap();
    assert!(!node.lockstep_poll(&mut lcm).unwrap());
    assert_eq!(node.counters().out_of_sequence, 1);
    lcm.publish(HIL_JOINT_COMMAND, &cmd(11, vec![1.0, 0.5]))
        .unwrap();
    assert!(node.lockstep_poll(&mut lcm).unwrap());
    pump(&mut lcm);
    let seen: Vec<_> = status.try_iter().collect();
    assert_eq!(seen.len(), 2);
    assert_eq!((seen[0].seq, seen[0].command_seq), (1, -1));
    assert_eq!(seen[0].tau_commanded, vec![0.0, 0.0]);
    assert_eq!((seen[1].seq, seen[1].command_seq), (2, 11));
    assert_eq!(seen[1].tau_commanded, vec![1.0, 0.5]);
    assert_eq!(node.sim().counters().rejected, 1);
}

#[test]
fn operator_messages_arm_and_quick_stop() {
    use lcmtypes::channels::HIL_OPERATOR;
    use lcmtypes::hil::OperatorCommand;
    let mut lcm = Lcm::memq().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/planar2dof_beacon.toml");
    let sim = Simulation::from_scenario(&Scenario::load(&path).unwrap()).unwrap();
    let mut node = PlantNode::new(&mut lcm, sim).unwrap();
    let status = listen::<JointStatus>(&mut lcm, HIL_JOINT_STATUS);
    let op = |command| OperatorCommand {
        command,
        source: "test".into(),
        ..Default::default()
    };
    lcm.publish(HIL_OPERATOR, &op(OperatorCommand::ARM))
        .unwrap();
    node.realtime_tick(&mut lcm).unwrap();
    pump(&mut lcm);
    let st = status.try_iter().last().unwrap();
    assert_eq!(st.session_id, 1);
    assert_eq!(st.drive_state, vec![JointStatus::ENABLED; 2]);
    lcm.publish(HIL_OPERATOR, &op(OperatorCommand::QUICK_STOP))
        .unwrap();
    node.realtime_tick(&mut lcm).unwrap();
    pump(&mut lcm);
    let st = status.try_iter().last().unwrap();
    assert_eq!(st.session_id, 0);
    assert_eq!(st.drive_state, vec![JointStatus::QUICK_STOP; 2]);
    // Arming needs a fault reset first; the new session has a new id.
    lcm.publish(HIL_OPERATOR, &op(OperatorCommand::FAULT_RESET))
        .unwrap();
    lcm.publish(HIL_OPERATOR, &op(OperatorCommand::ARM))
        .unwrap();
    node.realtime_tick(&mut lcm).unwrap();
    pump(&mut lcm);
    let st = status.try_iter().last().unwrap();
    assert_eq!(
        (st.session_id, st.drive_state[0]),
        (2, JointStatus::ENABLED)
    );
    lcm.publish(HIL_OPERATOR, &op(99)).unwrap();
    node.realtime_tick(&mut lcm).unwrap();
    assert_eq!(node.counters().unknown_operator, 1);
}
