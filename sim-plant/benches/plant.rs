//! Lockstep speed of the 6-DOF flexible-joint M-16iB plant (10 kHz RK4 substeps) as a multiple
//! of real time: each iteration simulates 1 s (1000 steps), so real-time factor = 1 s / time.
//!
//! `plant_exact_1s`: physics only, ABA at every RK4 stage. `plant_1s`: physics only with the
//! frozen-inertia integrator of the shipped scenario. `simulation_1s`: plus target, camera and
//! command handling.
//! `lockstep_memq_1s`: the whole lockstep loop through liblcm's memq:// with a controller that
//! answers every status with a gravity-holding command (encode, publish, decode both ways).

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use lcm::Lcm;
use lcmtypes::channels::{HIL_JOINT_COMMAND, HIL_JOINT_STATUS};
use lcmtypes::hil::{JointCommand, JointStatus};
use robot_model::{Coordinates, Data, gravity};
use sim_plant::edge::PlantNode;
use sim_plant::scenario::{Integrator, Scenario};
use sim_plant::sim::{CommandIn, Operator, Simulation};

fn m16ib(integrator: Integrator) -> (Simulation, Vec<f64>) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/m16ib_swinging.toml");
    let mut s = Scenario::load(&path).unwrap();
    s.plant.integrator = integrator;
    let mut sim = Simulation::from_scenario(&s).unwrap();
    sim.operator(Operator::Arm);
    // Motor torque that holds the initial pose against gravity.
    let model = sim.plant().model();
    let mut data = Data::new(model);
    let mut qm = vec![0.0; model.nv()];
    model.link_to_motor(&s.initial.q, &mut qm).unwrap();
    let g: Vec<f64> = gravity(model, &mut data, &qm, Coordinates::Motor)
        .unwrap()
        .iter()
        .copied()
        .collect();
    (sim, g)
}

fn benches(c: &mut Criterion) {
    let mut group = c.benchmark_group("m16ib_flexible");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(10));

    let (sim, g) = m16ib(Integrator::Exact);
    group.bench_function("plant_exact_1s", |b| {
        b.iter_batched(
            || sim.plant().clone(),
            |mut p| {
                for _ in 0..1000 {
                    p.step(black_box(&g), 1e-3).unwrap();
                }
                p
            },
            BatchSize::LargeInput,
        )
    });

    let (sim, g) = m16ib(Integrator::FrozenInertia);
    group.bench_function("plant_1s", |b| {
        b.iter_batched(
            || sim.plant().clone(),
            |mut p| {
                for _ in 0..1000 {
                    p.step(black_box(&g), 1e-3).unwrap();
                }
                p
            },
            BatchSize::LargeInput,
        )
    });

    group.bench_function("simulation_1s", |b| {
        b.iter_batched(
            || sim.clone(),
            |mut s| {
                let session = s.session_id();
                for k in 0..1000 {
                    s.handle_command(&CommandIn {
                        seq: k,
                        session_id: session,
                        torque_mode: true,
                        tau_motor: black_box(&g),
                    });
                    s.step();
                    while s.poll_camera().is_some() {}
                }
                s
            },
            BatchSize::LargeInput,
        )
    });

    group.bench_function("lockstep_memq_1s", |b| {
        b.iter_batched(
            || {
                let mut lcm = Lcm::memq().unwrap();
                let node = PlantNode::new(&mut lcm, sim.clone()).unwrap();
                let (tx, rx) = crossbeam_channel::bounded::<(i64, i64)>(16);
                lcm.subscribe_into(HIL_JOINT_STATUS, JointStatus::default(), move |_, m| {
                    let _ = tx.try_send((m.seq, m.session_id));
                })
                .unwrap();
                (lcm, node, rx)
            },
            |(mut lcm, mut node, rx)| {
                let mut cmd = JointCommand {
                    mode: JointCommand::TORQUE,
                    num_joints: g.len() as i32,
                    tau_motor: g.clone(),
                    ..Default::default()
                };
                node.publish(&mut lcm).unwrap();
                let mut steps = 0;
                while steps < 1000 {
                    while lcm.handle_timeout(Duration::ZERO).unwrap() {}
                    while let Ok((seq, session)) = rx.try_recv() {
                        cmd.seq = seq;
                        cmd.session_id = session;
                        lcm.publish(HIL_JOINT_COMMAND, &cmd).unwrap();
                    }
                    if node.lockstep_poll(&mut lcm).unwrap() {
                        steps += 1;
                    }
                }
                (lcm, node)
            },
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

criterion_group!(plant, benches);
criterion_main!(plant);
