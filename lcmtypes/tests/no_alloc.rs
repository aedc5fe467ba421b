//! The 1 kHz path does not allocate: encoding into a caller buffer and `decode_into` a
//! message of the same shape make zero heap allocations (counted by `alloc_counter`).

use lcmtypes::Message;
use lcmtypes::hil::{JointCommand, JointStatus};

#[test]
fn steady_state_encode_and_decode_into_do_not_allocate() {
    let mut status = JointStatus::with_joints(6);
    let mut cmd = JointCommand {
        num_joints: 6,
        tau_motor: vec![0.0; 6],
        ..Default::default()
    };
    let mut rx_status = JointStatus::default();
    let mut rx_cmd = JointCommand::default();
    let mut buf = [0u8; 1024];
    // First decode sizes the receiving Vecs.
    let n = status.encode(&mut buf).unwrap();
    rx_status.decode_into(&buf[..n]).unwrap();
    let n = cmd.encode(&mut buf).unwrap();
    rx_cmd.decode_into(&buf[..n]).unwrap();

    let allocs = alloc_counter::count(|| {
        for k in 0..1000 {
            status.seq = k;
            status.q_motor[k as usize % 6] = k as f64 * 1e-3;
            let n = status.encode(&mut buf).unwrap();
            rx_status.decode_into(&buf[..n]).unwrap();
            cmd.seq = k;
            cmd.tau_motor[0] = -(k as f64);
            let n = cmd.encode(&mut buf).unwrap();
            rx_cmd.decode_into(&buf[..n]).unwrap();
        }
    });
    assert_eq!(allocs, 0, "{allocs} allocations in 1000 cycles");
    assert_eq!(rx_status, status);
    assert_eq!(rx_cmd, cmd);
}
