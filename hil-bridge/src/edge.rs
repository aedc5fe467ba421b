//! LCM message <-> [`Bridge`](crate::Bridge) struct adapters (pure, no IO).
//!
//! The joint-status fill reuses the message's `Vec` capacity, so after the first message it
//! does not allocate.

use crate::bridge::{BridgeStatus, Command, DriveSummary, JointStatus, Mode, Operator, Trip};
use canopen::cia402::State;
use canopen::master::StopCause;
use lcmtypes::hil;

/// A decoded `joint_command` as a core command. Modes other than TORQUE mean zero torque.
pub fn command(m: &hil::JointCommand) -> Command<'_> {
    Command {
        seq: m.seq,
        session_id: m.session_id,
        mode: if m.mode == hil::JointCommand::TORQUE {
            Mode::Torque
        } else {
            Mode::ZeroTorque
        },
        tau_motor: &m.tau_motor,
    }
}

/// The operator command, `None` for an unknown code.
pub fn operator(m: &hil::OperatorCommand) -> Option<Operator> {
    match m.command {
        hil::OperatorCommand::ARM => Some(Operator::Arm),
        hil::OperatorCommand::DISARM => Some(Operator::Disarm),
        hil::OperatorCommand::QUICK_STOP => Some(Operator::QuickStop),
        hil::OperatorCommand::FAULT_RESET => Some(Operator::FaultReset),
        _ => None,
    }
}

/// `joint_status.drive_state` code.
pub fn drive_state_code(s: DriveSummary) -> i8 {
    match s {
        DriveSummary::Disabled => hil::JointStatus::DISABLED,
        DriveSummary::Ready => hil::JointStatus::READY,
        DriveSummary::Enabled => hil::JointStatus::ENABLED,
        DriveSummary::QuickStop => hil::JointStatus::QUICK_STOP,
        DriveSummary::Fault => hil::JointStatus::FAULT,
    }
}

/// `drive_status.cia402_state` code.
pub fn cia402_code(s: Option<State>) -> i8 {
    use hil::DriveStatus as D;
    match s {
        None => D::UNKNOWN,
        Some(State::NotReadyToSwitchOn) => D::NOT_READY_TO_SWITCH_ON,
        Some(State::SwitchOnDisabled) => D::SWITCH_ON_DISABLED,
        Some(State::ReadyToSwitchOn) => D::READY_TO_SWITCH_ON,
        Some(State::SwitchedOn) => D::SWITCHED_ON,
        Some(State::OperationEnabled) => D::OPERATION_ENABLED,
        Some(State::QuickStopActive) => D::QUICK_STOP_ACTIVE,
        Some(State::FaultReactionActive) => D::FAULT_REACTION_ACTIVE,
        Some(State::Fault) => D::FAULT,
    }
}

fn fill<T: Copy, U>(dst: &mut Vec<U>, src: &[T], f: impl Fn(T) -> U) {
    dst.clear();
    dst.extend(src.iter().map(|&x| f(x)));
}

/// Writes `s` into `out` (`utime` is the host time of the last TPDO, µs).
pub fn joint_status(s: &JointStatus, out: &mut hil::JointStatus) {
    out.utime = s.at.as_micros() as i64;
    out.seq = s.seq;
    out.command_seq = s.command_seq;
    out.session_id = s.session_id;
    out.num_joints = s.q_motor.len() as i32;
    fill(&mut out.q_motor, &s.q_motor, |x| x);
    fill(&mut out.qd_motor, &s.qd_motor, |x| x);
    fill(&mut out.tau_measured, &s.tau_measured, |x| x);
    fill(&mut out.tau_commanded, &s.tau_commanded, |x| x);
    fill(&mut out.drive_state, &s.drive_state, drive_state_code);
    fill(&mut out.fault_code, &s.fault_code, |c| c as i32);
}

/// Writes the bridge status message into `out`; `overruns` comes from the binary's cycle
/// thread. Reuses `out`'s arrays and strings, so after the first call it does not allocate.
pub fn bridge_status(s: &BridgeStatus, overruns: i64, out: &mut hil::BridgeStatus) {
    out.utime = s.at.as_micros() as i64;
    out.seq = s.seq;
    out.session_id = s.session_id;
    out.overruns = overruns;
    out.num_drives = s.drives.len() as i32;
    out.drives.resize_with(s.drives.len(), Default::default);
    for (o, d) in out.drives.iter_mut().zip(&s.drives) {
        *o = hil::DriveStatus {
            node_id: d.node as i8,
            joint: d.joint as i32,
            cia402_state: cia402_code(d.state),
            statusword: d.statusword as i32,
            controlword: d.controlword as i32,
            error_code: d.error_code as i32,
            heartbeat_age_us: d.heartbeat_age_us.map_or(-1, |a| a as i64),
            emcy_count: d.emcy_count as i64,
            pdo_timeouts: d.missed_feedback as i64,
            sdo_errors: d.sdo_errors as i64,
        };
    }
    out.num_buses = s.buses.len() as i32;
    out.buses.resize_with(s.buses.len(), Default::default);
    for (o, b) in out.buses.iter_mut().zip(&s.buses) {
        o.name.clear();
        o.name.push_str(&b.name);
        o.state = if b.faulted {
            hil::BusStatus::BUS_OFF
        } else if b.error_frames > 0 {
            hil::BusStatus::ERROR_WARNING
        } else {
            hil::BusStatus::ERROR_ACTIVE
        };
        o.load = b.measured_load;
        o.rx_frames = b.rx_frames as i64;
        o.tx_frames = b.tx_frames as i64;
        o.error_frames = b.error_frames as i64;
        o.tx_dropped = b.tx_dropped as i64;
    }
    let (stop, bus, node, code) = s
        .latched
        .map_or((hil::BridgeStatus::STOP_NONE, -1, 0, 0), stop_code);
    out.safety_stop = stop;
    out.safety_stop_bus = bus;
    out.safety_stop_node = node;
    out.safety_stop_code = code;
}

/// A latched trip as the bridge status's (safety_stop, bus, node, code).
fn stop_code(t: Trip) -> (i8, i32, i8, i32) {
    type B = hil::BridgeStatus;
    match t {
        Trip::Operator => (B::STOP_OPERATOR, -1, 0, 0),
        Trip::Watchdog => (B::STOP_WATCHDOG, -1, 0, 0),
        Trip::BusFault { bus } => (B::STOP_BUS_FAULT, bus as i32, 0, 0),
        Trip::Drive { bus, node, cause } => {
            let (stop, code) = match cause {
                StopCause::DriveFault => (B::STOP_DRIVE_FAULT, 0),
                StopCause::Emergency(c) => (B::STOP_EMERGENCY, c as i32),
                StopCause::HeartbeatLost => (B::STOP_HEARTBEAT_LOST, 0),
                StopCause::FeedbackLost => (B::STOP_FEEDBACK_LOST, 0),
                StopCause::UnexpectedNmtState(n) => (B::STOP_NMT_STATE, n as i32),
                StopCause::BusError(class) => (B::STOP_BUS_ERROR, class as i32),
                // A bus master's own quick stop is the bridge's (operator or watchdog), which
                // latches as such; reported as the operator's should it ever be the cause.
                StopCause::Commanded => (B::STOP_OPERATOR, 0),
            };
            (stop, bus as i32, node.map_or(0, |n| n.get() as i8), code)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcmtypes::Message;

    #[test]
    fn command_and_operator_codes() {
        let m = hil::JointCommand {
            seq: 7,
            session_id: 3,
            mode: hil::JointCommand::TORQUE,
            num_joints: 2,
            tau_motor: vec![0.5, -1.0],
            ..Default::default()
        };
        let c = command(&m);
        assert_eq!((c.seq, c.session_id, c.mode), (7, 3, Mode::Torque));
        assert_eq!(c.tau_motor, &[0.5, -1.0]);
        let z = hil::JointCommand { mode: 5, ..m };
        assert_eq!(command(&z).mode, Mode::ZeroTorque);
        let op = |c| hil::OperatorCommand {
            command: c,
            ..Default::default()
        };
        assert_eq!(operator(&op(1)), Some(Operator::Arm));
        assert_eq!(operator(&op(4)), Some(Operator::FaultReset));
        assert_eq!(operator(&op(9)), None);
    }

    #[test]
    fn joint_status_fills_and_encodes() {
        let s = JointStatus {
            at: canopen::Instant::from_micros(1234),
            seq: 5,
            command_seq: 4,
            session_id: 2,
            q_motor: vec![1.0, 2.0],
            qd_motor: vec![0.1, 0.2],
            tau_measured: vec![0.0, -0.5],
            tau_commanded: vec![0.0, -0.5],
            drive_state: vec![DriveSummary::Enabled, DriveSummary::Fault],
            fault_code: vec![0, 0x2310],
            ..Default::default()
        };
        let mut out = hil::JointStatus::default();
        joint_status(&s, &mut out);
        assert_eq!(out.utime, 1234);
        assert_eq!(
            out.drive_state,
            vec![hil::JointStatus::ENABLED, hil::JointStatus::FAULT]
        );
        assert_eq!(out.fault_code, vec![0, 0x2310]);
        let mut buf = [0u8; 512];
        let n = out.encode(&mut buf).unwrap();
        assert_eq!(hil::JointStatus::decode(&buf[..n]).unwrap(), out);
        assert_eq!(cia402_code(None), hil::DriveStatus::UNKNOWN);
    }

    #[test]
    fn bridge_status_fills_in_place_and_encodes() {
        use crate::bridge::{BusReport, DriveReport};
        let s = BridgeStatus {
            at: canopen::Instant::from_micros(5000),
            seq: 3,
            session_id: 9,
            drives: vec![
                DriveReport {
                    node: 1,
                    heartbeat_age_us: Some(120),
                    ..Default::default()
                },
                DriveReport {
                    node: 2,
                    joint: 1,
                    ..Default::default()
                },
            ],
            buses: vec![BusReport {
                name: "arm_a".into(),
                measured_load: 0.25,
                error_frames: 1,
                ..Default::default()
            }],
            ..Default::default()
        };
        let mut out = hil::BridgeStatus::default();
        bridge_status(&s, 4, &mut out);
        let caps = (out.drives.capacity(), out.buses[0].name.capacity());
        // A second fill reuses every array and string.
        bridge_status(&s, 4, &mut out);
        assert_eq!((out.drives.capacity(), out.buses[0].name.capacity()), caps);
        assert_eq!(
            (out.utime, out.seq, out.session_id, out.overruns),
            (5000, 3, 9, 4)
        );
        assert_eq!((out.num_drives, out.num_buses), (2, 1));
        assert_eq!(out.drives[0].heartbeat_age_us, 120);
        assert_eq!(out.drives[1].heartbeat_age_us, -1);
        assert_eq!(out.buses[0].name, "arm_a");
        assert_eq!(out.buses[0].state, hil::BusStatus::ERROR_WARNING);
        assert_eq!(
            (out.safety_stop, out.safety_stop_bus, out.safety_stop_node),
            (hil::BridgeStatus::STOP_NONE, -1, 0)
        );
        let bytes = out.encode_to_vec().unwrap();
        assert_eq!(hil::BridgeStatus::decode(&bytes).unwrap(), out);
    }

    #[test]
    fn a_latched_stop_is_reported_with_its_bus_node_and_code() {
        use canopen::cia301::NodeId;
        type B = hil::BridgeStatus;
        let node = NodeId::new(5).ok();
        let drive = |cause| Trip::Drive {
            bus: 1,
            node,
            cause,
        };
        let cases = [
            (Trip::Watchdog, (B::STOP_WATCHDOG, -1, 0, 0)),
            (Trip::Operator, (B::STOP_OPERATOR, -1, 0, 0)),
            (Trip::BusFault { bus: 0 }, (B::STOP_BUS_FAULT, 0, 0, 0)),
            (
                drive(StopCause::HeartbeatLost),
                (B::STOP_HEARTBEAT_LOST, 1, 5, 0),
            ),
            (
                drive(StopCause::FeedbackLost),
                (B::STOP_FEEDBACK_LOST, 1, 5, 0),
            ),
            (drive(StopCause::DriveFault), (B::STOP_DRIVE_FAULT, 1, 5, 0)),
            (
                drive(StopCause::Emergency(0x2310)),
                (B::STOP_EMERGENCY, 1, 5, 0x2310),
            ),
            (
                drive(StopCause::UnexpectedNmtState(
                    canopen::cia301::NmtState::Stopped,
                )),
                (B::STOP_NMT_STATE, 1, 5, 4),
            ),
            (
                Trip::Drive {
                    bus: 0,
                    node: None,
                    cause: StopCause::BusError(0x40),
                },
                (B::STOP_BUS_ERROR, 0, 0, 0x40),
            ),
        ];
        for (trip, want) in cases {
            let s = BridgeStatus {
                latched: Some(trip),
                ..Default::default()
            };
            let mut out = B::default();
            bridge_status(&s, 0, &mut out);
            let got = (
                out.safety_stop,
                out.safety_stop_bus,
                out.safety_stop_node,
                out.safety_stop_code,
            );
            assert_eq!(got, want, "{trip:?}");
        }
    }
}
