//! Kinematics and rigid-body dynamics shared by the controller (nominal model) and the plant
//! (truth model), in the Pinocchio style: an immutable [`Model`] loaded from URDF plus a drive
//! TOML, a preallocated [`Data`] workspace, and one free function per algorithm taking
//! `(model, data, q, ...)`, writing into `data` and returning a reference to its output.
//! No algorithm call allocates; gravity is a model field; nothing reads a clock.
//!
//! Coordinates: every call takes a [`Coordinates`]. `Motor` is the paper's convention (q = motor
//! rotation, tau = motor torque, `q_motor = N q_link`, `tau_motor = tau_link / N`, rotor inertia
//! on the diagonal of M); `Link` is the URDF joint angle with rigid links only (no rotor inertia),
//! for a flexible-joint plant that integrates rotors separately.
//!
//! The paper's tailored pieces: [`AnthropomorphicArm`] (section II.B: wrist point W, its 3x3
//! Jacobian, arm and wrist inverse kinematics) and [`SimplifiedArm`] (section III.B: J1-J3
//! M, C, G with J4-J6 frozen). Measured bounds and benchmarks: `robot-model/README.md`.
//!
//! ```
//! use robot_model::{Coordinates, Data, Model, ReferenceFrame, crba, rnea, frame_jacobian};
//! let model = Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap();
//! let mut data = Data::new(&model);
//! let q = [0.0, 0.3, -0.2, 0.0, 0.5, 0.0];
//! let (qd, qdd) = ([0.0; 6], [0.0; 6]);
//! // Motor torques that hold the arm still: within the paper's 4, 4, 2, 2, 1, 1 Nm limits.
//! let tau = rnea(&model, &mut data, &q, &qd, &qdd, Coordinates::Motor).unwrap();
//! assert!(tau.iter().zip(model.torque_limits()).all(|(t, lim)| t.abs() < lim));
//! let m = crba(&model, &mut data, &q, Coordinates::Motor).unwrap();
//! assert!(m[(0, 0)] > 0.0);
//! let wrist = model.frame_id("wrist").unwrap();
//! let mut j = nalgebra::Matrix6xX::zeros(model.nv());
//! frame_jacobian(&model, &mut data, &q, wrist, ReferenceFrame::World, Coordinates::Link, &mut j)
//!     .unwrap();
//! // The wrist point W does not move with J4..J6.
//! assert!(j.columns(3, 3).norm() < 1e-12);
//! ```

mod aba;
mod crba;
mod data;
pub mod drives;
mod energy;
mod error;
mod kinematics;
mod model;
mod reduced;
mod rnea;
pub mod spatial;
mod urdf;
mod wrist;

pub use aba::aba;
pub use crba::crba;
pub use data::Data;
pub use energy::{kinetic_energy, potential_energy};
pub use error::{Error, Result};
pub use kinematics::{ReferenceFrame, forward_kinematics, frame_jacobian, frame_jdot_qd};
pub use model::{Coordinates, Drive, Frame, FrameId, Joint, JointKind, Model};
pub use reduced::{ArmDynamics, SimplifiedArm};
pub use rnea::{coriolis_matrix, gravity, nonlinear_effects, rnea};
pub use spatial::Se3;
pub use wrist::AnthropomorphicArm;

/// Directory of a robot shipped in `robot-model/robots/` (e.g. `"planar2dof"`, `"m16ib20"`,
/// `"ur5"`), for [`Model::from_robot_dir`].
pub fn robot_dir(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("robots")
        .join(name)
}
