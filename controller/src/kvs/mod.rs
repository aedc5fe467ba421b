//! Kinematic visual servoing: the online trajectory generator that produces `q_d`, `qd_d`,
//! `qdd_d` for RDC.

pub mod jacobian;
pub mod optimal;
