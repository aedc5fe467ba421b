//! Known values that the C and Java programs construct or check field by field.

use super::lcmtest::{AllTypes, Inner, Node};
use lcmtypes::hil::{BridgeStatus, BusStatus, DriveStatus, JointStatus};

pub fn joint_status() -> JointStatus {
    JointStatus {
        utime: 1_700_000_000_123_456,
        seq: 42,
        command_seq: 41,
        session_id: -7,
        num_joints: 6,
        q_motor: vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
        qd_motor: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        tau_measured: vec![-1.5, 0.0, 1.5, 2.5, -3.5, 1e-9],
        tau_commanded: vec![10.0, 20.0, 30.0, 40.0, 50.0, 60.0],
        drive_state: vec![0, 1, 2, 3, 4, 2],
        fault_code: vec![0, 0, 0, 0, 0x2310, -1],
    }
}

pub fn bridge_status() -> BridgeStatus {
    BridgeStatus {
        utime: 5,
        seq: 6,
        session_id: 7,
        overruns: 8,
        num_drives: 2,
        drives: vec![
            DriveStatus {
                node_id: 1,
                joint: 0,
                cia402_state: DriveStatus::OPERATION_ENABLED,
                statusword: 0x1237,
                controlword: 0x000f,
                error_code: 0,
                heartbeat_age_us: 1500,
                emcy_count: 1,
                pdo_timeouts: 2,
                sdo_errors: 3,
            },
            DriveStatus {
                node_id: 127,
                joint: 5,
                cia402_state: DriveStatus::UNKNOWN,
                statusword: 0xffff,
                controlword: 0x0080,
                error_code: 0x7500,
                heartbeat_age_us: i64::MAX,
                emcy_count: 4,
                pdo_timeouts: 5,
                sdo_errors: 6,
            },
        ],
        num_buses: 1,
        buses: vec![BusStatus {
            name: "can0".into(),
            state: BusStatus::ERROR_PASSIVE,
            load: 0.375,
            rx_frames: 100,
            tx_frames: 200,
            error_frames: 3,
            tx_dropped: 0,
        }],
        safety_stop: BridgeStatus::STOP_EMERGENCY,
        safety_stop_bus: 1,
        safety_stop_node: 127,
        safety_stop_code: 0x2310,
    }
}

pub fn all_types() -> AllTypes {
    let leaf = |value| Node {
        value,
        num_children: 0,
        children: vec![],
    };
    let mut cube = [[[0i8; 4]; 3]; 2];
    for (i, plane) in cube.iter_mut().enumerate() {
        for (j, row) in plane.iter_mut().enumerate() {
            for (k, x) in row.iter_mut().enumerate() {
                *x = (i * 12 + j * 4 + k) as i8 - 10;
            }
        }
    }
    AllTypes {
        b: 255,
        flag: true,
        i8: -128,
        i16: -32768,
        i32: 123_456_789,
        i64: -1_234_567_890_123,
        f32: 3.25,
        f64: -1e300,
        name: "hello".into(),
        fixed: [0.1, 0.2, 0.3],
        bytes: [0, 1, 0x7f, 0xff],
        flags: [true, false],
        labels: ["a".into(), "bc".into()],
        n: 2,
        m: 3,
        a: vec![1.5, -2.5],
        b2: vec![3.0, 4.0],
        c: vec![i64::MIN, i64::MAX],
        names: vec!["x".into(), "".into()],
        rows: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        cols: [vec![7, 8, 9], vec![-7, -8, -9]],
        grid: vec![vec![0.5, 1.5, 2.5], vec![-0.5, -1.5, -2.5]],
        cube,
        big: std::array::from_fn(|i| i as f64 * 0.25),
        one: Inner {
            id: 1,
            k: 2,
            v: vec![0.25, 0.5],
        },
        pair: [
            Inner {
                id: 2,
                k: 0,
                v: vec![],
            },
            Inner {
                id: 3,
                k: 1,
                v: vec![9.0],
            },
        ],
        many: (10..13)
            .map(|id| Inner {
                id,
                k: 0,
                v: vec![],
            })
            .collect(),
        tree: Node {
            value: 1,
            num_children: 2,
            children: vec![
                leaf(2),
                Node {
                    value: 3,
                    num_children: 1,
                    children: vec![leaf(4)],
                },
            ],
        },
    }
}
