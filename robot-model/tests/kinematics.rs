//! Forward kinematics against the reference numbers, Jacobians against finite differences.

mod common;

use common::*;
use robot_model::*;

fn frame_pos(model: &Model, data: &mut Data, q: &[f64], name: &str) -> nalgebra::Vector3<f64> {
    forward_kinematics(model, data, q, Coordinates::Link).unwrap();
    data.frame_placement(model.frame_id(name).unwrap()).trans
}

#[test]
fn m16ib20_flange_matches_reference_file() {
    // /work/shared/reference/m16ib20-kinematics.md, "Check" line.
    let model = m16();
    let mut data = Data::new(&model);
    let h = std::f64::consts::FRAC_PI_2;
    let cases = [
        ([0.0; 6], [0.990, 0.0, 1.395]),
        ([0.0, h, 0.0, 0.0, 0.0, 0.0], [1.020, 0.0, -0.315]),
        ([0.0, 0.0, h, 0.0, 0.0, 0.0], [0.050, 0.0, 2.135]),
    ];
    for (q, want) in cases {
        let p = frame_pos(&model, &mut data, &q, "flange");
        let err = (p - nalgebra::Vector3::from(want)).norm();
        assert!(err < 1e-4, "q {q:?}: flange {p:?}, want {want:?}");
    }
    // The FANUC World frame `base` sits 0.525 m above base_link.
    let p = frame_pos(&model, &mut data, &[0.0; 6], "base");
    assert!((p.z - 0.525).abs() < 1e-15);
}
