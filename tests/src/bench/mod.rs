//! The bench runner: scenario files ([`scenario`]) and the process supervisor.

pub mod scenario;
