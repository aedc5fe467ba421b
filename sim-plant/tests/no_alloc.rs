//! The 1 kHz loop allocates nothing after start-up: a counting global allocator watches
//! `Simulation::step`, command handling and camera polling of the 6-DOF flexible plant.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use sim_plant::scenario::{Integrator, Scenario};
use sim_plant::sim::{CommandIn, Operator, Simulation};

struct Counting;

static ALLOCS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator unchanged, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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
        let before = ALLOCS.load(Ordering::Relaxed);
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
        let after = ALLOCS.load(Ordering::Relaxed);
        assert_eq!(after - before, 0, "{integrator:?}: allocations in the loop");
        assert!(frames > 0, "no camera frames");
        assert!(sim.counters().rejected >= 2);
    }
}
