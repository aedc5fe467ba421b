//! Shared helpers for the integration tests.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robot_model::{Model, robot_dir};

pub fn m16() -> Model {
    Model::from_robot_dir(robot_dir("m16ib20")).expect("shipped m16ib20 loads")
}

pub fn planar() -> Model {
    Model::from_robot_dir(robot_dir("planar2dof")).expect("shipped planar2dof loads")
}

pub fn ur5() -> Model {
    Model::from_robot_dir(robot_dir("ur5")).expect("shipped ur5 loads")
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Random vector with entries uniform in [-a, a].
pub fn rand_vec(rng: &mut ChaCha8Rng, n: usize, a: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(-a..=a)).collect()
}
