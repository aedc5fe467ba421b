//! The 1 kHz loop allocates nothing after start-up: `alloc_counter::count` watches
//! `Simulation::step`, command handling and camera polling of the 6-DOF flexible plant.
//! It counts this thread only, which is the whole loop: the plant spawns no threads.

use std::path::Path;

use sim_plant::scenario::{Integrator, Scenario};
use sim_plant::sim::{CommandIn, Operator, Simulation};

#[test]
fn step_loop_does_not_allocate() {
    // The exact integrator is slow in debug builds: fewer steps, still three camera frames.
    for (integrator, steps) in [(Integrator::Exact, 120), (Integrator::FrozenInertia, 300)] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/m16ib_swinging.toml");
        let mut s = Scenario::load(&path).unwrap();
        s.plant.integrator = integrator;
        s.camera.drop_probability = 0.1;
        let mut sim = Simulation::from_scenario(&s).unwrap();
        sim.operator(Operator::Arm);
        let session = sim.session_id();
        let tau = [0.1, -0.2, 0.1, 0.0, 0.05, 0.0];
        let bad = [f64::NAN; 6];
        let mut frames = 0;
        let allocs = alloc_counter::count(|| {
            for k in 0..steps {
                let t: &[f64] = if k % 50 == 7 { &bad } else { &tau };
                sim.handle_command(&CommandIn {
                    seq: k,
                    session_id: session,
                    torque_mode: true,
                    tau_motor: t,
                });
                sim.step();
                while sim.poll_camera().is_some() {
                    frames += 1;
                }
            }
        });
        assert_eq!(
            allocs, 0,
            "{integrator:?}: {allocs} allocations in {steps} steps"
        );
        assert!(frames > 0, "no camera frames");
        assert!(sim.counters().rejected >= 2);
    }
}
