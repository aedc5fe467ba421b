use super::*;
use nalgebra::{DMatrix, DVector};

fn problem(cfg: &OptimalKvsConfig, q_goal: Vector3<f64>, qd_goal: Vector3<f64>) -> QpProblem {
    let mut pr = QpProblem {
        id: 1,
        n: cfg.horizon,
        m: Matrix3::new(0.02, 0.004, 0.0, 0.004, 0.015, 0.002, 0.0, 0.002, 0.008),
        c: Matrix3::new(0.001, 0.0, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0, 0.0005),
        g: Vector3::new(0.0, 1.5, 0.6),
        ..QpProblem::default()
    };
    for i in 0..cfg.horizon {
        let t = (i + 1) as f64 * cfg.dt;
        pr.q_tgt[i] = q_goal + qd_goal * t;
        pr.qd_tgt[i] = qd_goal;
    }
    pr
}

/// Independent check: the same QP without inequality constraints, condensed and solved densely.
fn unconstrained_reference(cfg: &OptimalKvsConfig, pr: &QpProblem) -> DVector<f64> {
    let n = cfg.horizon;
    let t = cfg.dt;
    // Per joint the problem decouples; build for each joint a 2N x N map from u to states.
    let mut u_all = DVector::zeros(3 * n);
    for a in 0..3 {
        let mut gq = DMatrix::zeros(n, n);
        let mut gv = DMatrix::zeros(n, n);
        let mut q_free = DVector::zeros(n);
        let mut v_free = DVector::zeros(n);
        for i in 1..=n {
            let ti = i as f64 * t;
            q_free[i - 1] = pr.q0[a] + pr.qd0[a] * ti;
            v_free[i - 1] = pr.qd0[a];
            for j in 0..i {
                // u_j acts for (i - j) steps.
                let k = (i - j) as f64;
                gq[(i - 1, j)] = t * t * (k - 0.5);
                gv[(i - 1, j)] = t;
            }
        }
        let mut w = DVector::from_element(n, 1.0);
        w[n - 1] += cfg.lambda;
        let wq = DMatrix::from_diagonal(&w);
        let wv = DMatrix::from_diagonal(&(w.clone() * cfg.mu));
        let eq = DVector::from_fn(n, |i, _| pr.q_tgt[i][a]) - q_free;
        let ev = DVector::from_fn(n, |i, _| pr.qd_tgt[i][a]) - v_free;
        // Jerk term: 1/2 w |D u - e0|^2 with (D u)_j = u_j - u_{j-1}, e0 = (qdd0, 0, ...).
        let dm = DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                1.0
            } else if i == j + 1 {
                -1.0
            } else {
                0.0
            }
        });
        let mut e0 = DVector::zeros(n);
        e0[0] = pr.qdd0[a];
        let wj = cfg.jerk_weight;
        let h = gq.transpose() * &wq * &gq + gv.transpose() * &wv * &gv + dm.transpose() * &dm * wj;
        let g = gq.transpose() * &wq * eq + gv.transpose() * &wv * ev + dm.transpose() * e0 * wj;
        let u = h.cholesky().unwrap().solve(&g);
        for j in 0..n {
            u_all[3 * j + a] = u[j];
        }
    }
    u_all
}

#[test]
fn unconstrained_solution_matches_dense_condensed_solve() {
    let cfg = OptimalKvsConfig {
        v_max: [1e4; 3],
        tau_max: [1e6; 3],
        ..OptimalKvsConfig::default()
    };
    let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
    let mut pr = problem(
        &cfg,
        Vector3::new(0.3, -0.2, 0.1),
        Vector3::new(1.0, 0.0, -0.5),
    );
    pr.qd0 = Vector3::new(0.2, 0.1, 0.0);
    let mut plan = QpPlan::default();
    qp.solve(&pr, &mut plan);
    assert_eq!(plan.status, PlanStatus::Solved);
    let u_ref = unconstrained_reference(&cfg, &pr);
    let scale = u_ref.amax();
    let mut worst = 0.0f64;
    for j in 0..cfg.horizon {
        for a in 0..3 {
            worst = worst.max((plan.qdd[j][a] - u_ref[3 * j + a]).abs());
        }
    }
    assert!(worst < 1e-4 * scale, "worst {worst} of scale {scale}");
    // The state sequence obeys the double integrator of eq 11.
    let (mut q, mut qd) = (pr.q0, pr.qd0);
    for j in 0..cfg.horizon {
        q += qd * cfg.dt + plan.qdd[j] * (0.5 * cfg.dt * cfg.dt);
        qd += plan.qdd[j] * cfg.dt;
        assert!((q - plan.q[j]).amax() < 1e-7);
        assert!((qd - plan.qd[j]).amax() < 1e-6);
    }
}

/// The jerk term (`jerk_weight`) is the cost 1/2 w sum (qdd(j) - qdd(j - 1))^2 with qdd(-1) =
/// `qdd0`: the sparse solve matches the dense reference with it, and it smooths the plan (the
/// largest step-to-step change, counting the jump from `qdd0`, shrinks).
#[test]
fn jerk_term_matches_dense_reference_and_smooths_the_plan() {
    let base = OptimalKvsConfig {
        v_max: [1e4; 3],
        tau_max: [1e6; 3],
        ..OptimalKvsConfig::default()
    };
    let mut pr = problem(
        &base,
        Vector3::new(0.3, -0.2, 0.1),
        Vector3::new(1.0, 0.0, -0.5),
    );
    pr.qd0 = Vector3::new(0.2, 0.1, 0.0);
    pr.qdd0 = Vector3::new(-50.0, 20.0, 0.0);
    let max_jump = |plan: &QpPlan| {
        let mut prev = pr.qdd0;
        let mut m = 0.0f64;
        for j in 0..base.horizon {
            m = m.max((plan.qdd[j] - prev).amax());
            prev = plan.qdd[j];
        }
        m
    };
    let mut jumps = Vec::new();
    for w in [0.0, 1e-6, 1e-4] {
        let cfg = OptimalKvsConfig {
            jerk_weight: w,
            ..base.clone()
        };
        let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
        let mut plan = QpPlan::default();
        qp.solve(&pr, &mut plan);
        assert_eq!(plan.status, PlanStatus::Solved, "w {w}");
        let u_ref = unconstrained_reference(&cfg, &pr);
        let scale = u_ref.amax();
        let worst = (0..cfg.horizon)
            .flat_map(|j| (0..3).map(move |a| (j, a)))
            .map(|(j, a)| (plan.qdd[j][a] - u_ref[3 * j + a]).abs())
            .fold(0.0f64, f64::max);
        assert!(
            worst < 1e-4 * scale,
            "w {w}: worst {worst} of scale {scale}"
        );
        jumps.push(max_jump(&plan));
    }
    assert!(
        jumps[1] < 0.5 * jumps[0] && jumps[2] < 0.5 * jumps[1],
        "largest qdd step change per weight 0, 1e-6, 1e-4: {jumps:?}"
    );
}

#[test]
fn torque_and_velocity_limits_hold_when_the_target_is_far() {
    let cfg = OptimalKvsConfig {
        v_max: [3.0, 3.0, 3.0],
        ..OptimalKvsConfig::default()
    };
    let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
    let pr = problem(&cfg, Vector3::new(2.0, -1.5, 1.0), Vector3::zeros());
    let mut plan = QpPlan::default();
    // Solve twice: the second goes through the value-update path.
    qp.solve(&pr, &mut plan);
    qp.solve(&pr, &mut plan);
    assert_eq!(plan.status, PlanStatus::Solved);
    let mut max_ratio = 0.0f64;
    let mut qd_prev = pr.qd0;
    for j in 0..cfg.horizon {
        let tau = pr.m * plan.qdd[j] + pr.c * qd_prev + pr.g;
        for a in 0..3 {
            let r = tau[a].abs() / cfg.tau_max[a];
            assert!(
                r <= 1.0 + 1e-5,
                "step {j} joint {a}: tau {} limit {}",
                tau[a],
                cfg.tau_max[a]
            );
            max_ratio = max_ratio.max(r);
            assert!(plan.qd[j][a].abs() <= cfg.v_max[a] + 1e-5);
        }
        qd_prev = plan.qd[j];
    }
    // The limits are active: an unconstrained move to 2 rad in 33 ms needs far more torque.
    assert!(max_ratio > 0.999, "torque limit not reached: {max_ratio}");
    assert!(plan.velocity_rows, "3 rad/s can bind, the rows must stay");
}

#[test]
fn dropping_unbindable_velocity_rows_keeps_the_solution() {
    let far = OptimalKvsConfig {
        v_max: [1e4; 3],
        ..OptimalKvsConfig::default()
    };
    let pr = problem(
        &far,
        Vector3::new(2.0, -1.5, 1.0),
        Vector3::new(0.5, 0.0, 0.0),
    );
    let mut qp = OptimalKvsQp::with_time_limit(far.clone(), false).unwrap();
    let bound = qp.velocity_bound(&pr).unwrap();
    let mut lean = QpPlan::default();
    qp.solve(&pr, &mut lean);
    assert_eq!(lean.status, PlanStatus::Solved);
    assert!(!lean.velocity_rows);
    // Limits just under the bound keep the rows, but no feasible plan can reach them: the
    // full form (forced here; `solve` would take the lean plan, which is within them) agrees.
    let near = OptimalKvsConfig {
        v_max: [0.999 * bound; 3],
        ..far
    };
    let mut qp = OptimalKvsQp::with_time_limit(near.clone(), false).unwrap();
    let mut full = QpPlan::default();
    qp.solve_form(&pr, false, &mut full);
    assert_eq!(full.status, PlanStatus::Solved);
    assert!(full.velocity_rows);
    let mut auto = QpPlan::default();
    qp.solve(&pr, &mut auto);
    assert!(!auto.velocity_rows, "lean plan within v_max kept");
    assert_eq!(auto.qd[..near.horizon], lean.qd[..near.horizon]);
    let scale = (0..far.horizon).fold(0.0f64, |m, j| m.max(full.qdd[j].amax()));
    for j in 0..far.horizon {
        // Same optimum to the solver tolerance (1e-6; qdd is a velocity difference / T, so
        // it carries it amplified: measured 2e-4 of the largest acceleration).
        let d = (lean.qdd[j] - full.qdd[j]).amax();
        assert!(d < 1e-3 * scale, "step {j}: {d} of {scale}");
        assert!(full.qd[j].amax() < bound);
    }
}

#[test]
fn torque_reserve_keeps_the_plan_inside_the_tightened_bound() {
    // Same far target as above, a quarter of each limit kept back for the feedback terms.
    let cfg = OptimalKvsConfig {
        v_max: [3.0, 3.0, 3.0],
        tau_reserve: 0.25,
        ..OptimalKvsConfig::default()
    };
    let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
    let pr = problem(&cfg, Vector3::new(2.0, -1.5, 1.0), Vector3::zeros());
    let mut plan = QpPlan::default();
    qp.solve(&pr, &mut plan);
    assert_eq!(plan.status, PlanStatus::Solved);
    assert!(plan.iterations > 0 && plan.iterations <= cfg.solver_max_iter);
    let mut max_ratio = 0.0f64;
    let mut qd_prev = pr.qd0;
    for j in 0..cfg.horizon {
        let tau = pr.m * plan.qdd[j] + pr.c * qd_prev + pr.g;
        for a in 0..3 {
            max_ratio = max_ratio.max(tau[a].abs() / cfg.tau_max[a]);
        }
        qd_prev = plan.qd[j];
    }
    assert!(max_ratio <= 0.75 + 1e-5, "ratio {max_ratio}");
    assert!(
        max_ratio > 0.749,
        "tightened limit not reached: {max_ratio}"
    );
    let bad = OptimalKvsConfig {
        tau_reserve: 1.0,
        ..OptimalKvsConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "kvs.optimal.tau_reserve");
}

#[test]
fn inline_plan_applies_its_first_acceleration_at_the_request_step() {
    let mut kvs = OptimalKvs::new(OptimalKvsConfig::default(), false).unwrap();
    let n = kvs.config().horizon;
    let tq = vec![Vector3::new(0.1, -0.05, 0.02); n];
    let tqd = vec![Vector3::zeros(); n];
    let mut out = KvsReference3::default();
    let horizon = Some(unit_horizon(&tq, &tqd));
    let inp = OptimalKvsInputs {
        q: Vector3::zeros(),
        qd: Vector3::zeros(),
        horizon,
    };
    kvs.step(0, &inp, &mut out);
    assert_eq!(out.source, ReferenceSource::Plan);
    // The reference state is still the start; the plan accelerates towards +0.1 at once.
    assert_eq!(out.q_d, Vector3::zeros());
    assert!(out.qdd_d.x > 1.0 && out.qdd_d.y < -1.0, "{:?}", out.qdd_d);
    assert!(out.last_iterations > 0);
    assert_eq!(kvs.last_iterations(), out.last_iterations);
}

#[test]
fn impossible_start_velocity_is_reported_infeasible() {
    let cfg = OptimalKvsConfig {
        v_max: [1.0; 3],
        tau_max: [0.01; 3],
        ..OptimalKvsConfig::default()
    };
    let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
    let mut pr = problem(&cfg, Vector3::zeros(), Vector3::zeros());
    pr.g = Vector3::zeros();
    pr.qd0 = Vector3::new(20.0, 0.0, 0.0); // cannot brake to 1 rad/s in one step with 0.01 Nm
    let mut plan = QpPlan::default();
    qp.solve(&pr, &mut plan);
    assert_eq!(plan.status, PlanStatus::Infeasible);
    // Bad numbers are refused without calling the solver.
    pr.qd0 = Vector3::new(f64::NAN, 0.0, 0.0);
    qp.solve(&pr, &mut plan);
    assert_eq!(plan.status, PlanStatus::Failed);
}

/// Joint targets with the frozen model M = 0.01 I, C = 0, G = 0.
fn unit_horizon<'a>(q_tgt: &'a [Vector3<f64>], qd_tgt: &'a [Vector3<f64>]) -> HorizonInput<'a> {
    HorizonInput {
        q_tgt,
        qd_tgt,
        m: Matrix3::from_diagonal_element(0.01),
        c: Matrix3::zeros(),
        g: Vector3::zeros(),
    }
}

/// A perfectly tracking plant (q = q_d one step later) driven by OptimalKvs towards a target
/// moving at constant velocity; returns the final position error and the KVS.
fn run_kvs(mut kvs: OptimalKvs, steps: i64, wait_for_worker: bool) -> (f64, OptimalKvs) {
    let cfg = kvs.config().clone();
    let (period, n) = (cfg.horizon, cfg.horizon + cfg.plan_lead_steps);
    let mut prev: Option<KvsReference3> = None;
    let v_t = Vector3::new(0.5, -0.3, 0.2);
    let q_t0 = Vector3::new(0.8, 0.4, -0.3);
    let target = |k: i64| q_t0 + v_t * (k as f64 * cfg.dt);
    let mut q = Vector3::zeros();
    let mut qd = Vector3::zeros();
    let mut out = KvsReference3::default();
    let mut tq = vec![Vector3::zeros(); n];
    let mut tqd = vec![Vector3::zeros(); n];
    for k in 0..steps {
        let new_period = k % period as i64 == 0;
        if new_period {
            for i in 0..n {
                tq[i] = target(k + 1 + i as i64);
                tqd[i] = v_t;
            }
        }
        let horizon = new_period.then(|| unit_horizon(&tq, &tqd));
        kvs.step(k, &OptimalKvsInputs { q, qd, horizon }, &mut out);
        assert!(
            out.q_d
                .iter()
                .chain(out.qdd_d.iter())
                .all(|v| v.is_finite())
        );
        // The reference is one double-integrator trajectory across plans, extensions and the
        // bridge to a held plan: no jump when a plan takes over (trapezoid update of eq 11).
        if let Some(p) = prev
            && out.source != ReferenceSource::Hold
            && p.source != ReferenceSource::Hold
        {
            let step = out.q_d - p.q_d - 0.5 * cfg.dt * (p.qd_d + out.qd_d);
            // Plans meet eq 11 to the solver tolerance (~2e-9 rad here); a jump from a plan
            // made for another start state is ~qd d T, 1e-3 rad and more.
            assert!(
                step.amax() < 1e-7,
                "step {k}: jump {step:?} ({:?})",
                out.source
            );
        }
        prev = Some(out);
        // Ideal RDC: the joint follows the reference exactly.
        q = out.q_d;
        qd = out.qd_d;
        if wait_for_worker && new_period {
            wait_for_worker_plan(&kvs, true);
        }
    }
    ((q - target(steps - 1)).norm(), kvs)
}

#[test]
fn inline_kvs_converges_to_moving_target_within_limits() {
    let kvs = OptimalKvs::new(OptimalKvsConfig::default(), false).unwrap();
    let (err, kvs) = run_kvs(kvs, 2000, false);
    let c = kvs.counters();
    assert!(err < 1e-3, "final error {err} rad");
    assert_eq!(c.requests, 61);
    assert_eq!(c.plans_applied, 61);
    assert_eq!(
        c.failed + c.infeasible + c.late + c.busy + c.fallback_steps,
        0
    );
}

#[test]
fn worker_thread_plans_are_applied() {
    // No wall-time limit: this tests the plumbing, not the machine's load.
    let cfg = OptimalKvsConfig {
        solver_time_limit: 1e3,
        ..OptimalKvsConfig::default()
    };
    let kvs = OptimalKvs::new(cfg, true).unwrap();
    let (err, kvs) = run_kvs(kvs, 2000, true);
    let c = kvs.counters();
    assert!(err < 1e-3, "final error {err} rad");
    assert_eq!(c.plans_applied, c.requests, "{c:?}");
}

#[test]
fn late_plans_fall_back_to_the_safe_servo_and_are_counted() {
    // With zero allowed delay every worker plan (collected at least one step later) is late.
    let cfg = OptimalKvsConfig {
        max_plan_delay_steps: 0,
        solver_time_limit: 1e3,
        ..OptimalKvsConfig::default()
    };
    let kvs = OptimalKvs::new(cfg, true).unwrap();
    let (err, kvs) = run_kvs(kvs, 4000, true);
    let c = kvs.counters();
    assert_eq!(c.plans_applied, 0);
    assert_eq!(c.late, c.requests, "{c:?}");
    assert!(c.fallback_steps > 3900, "{c:?}");
    // The safe servo (gain 2/s) still converges on a constant-velocity target, with the
    // velocity-lag error v / k = 0.62 / 2 rad shrinking as the servo tracks qd_tgt.
    assert!(err < 0.02, "final error {err}");
}

#[test]
fn config_errors_name_the_field() {
    let bad = OptimalKvsConfig {
        horizon: 1000,
        ..OptimalKvsConfig::default()
    };
    assert_eq!(
        OptimalKvsQp::new(bad).err().unwrap().field,
        "kvs.optimal.horizon"
    );
    let bad = OptimalKvsConfig {
        tau_max: [1.0, 0.0, 1.0],
        ..OptimalKvsConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "kvs.optimal.tau_max");
}

#[test]
fn dropping_with_an_uncollected_plan_does_not_hang() {
    // Two requests without stepping in between: the worker finishes the first and blocks on
    // handing it over; drop must still return.
    let mut kvs = OptimalKvs::new(
        OptimalKvsConfig {
            solver_time_limit: 1e3,
            ..OptimalKvsConfig::default()
        },
        true,
    )
    .unwrap();
    let n = kvs.config().horizon;
    let tq = vec![Vector3::new(0.1, 0.0, 0.0); n];
    let tqd = vec![Vector3::zeros(); n];
    let mut out = KvsReference3::default();
    for k in 0..3 {
        let horizon = Some(unit_horizon(&tq, &tqd));
        kvs.step(
            k,
            &OptimalKvsInputs {
                q: Vector3::zeros(),
                qd: Vector3::zeros(),
                horizon,
            },
            &mut out,
        );
    }
    wait_for_worker_plan(&kvs, false);
    drop(kvs);
}

#[test]
fn plan_lead_holds_each_plan_until_its_start_step() {
    let cfg = OptimalKvsConfig {
        plan_lead_steps: 4,
        ..OptimalKvsConfig::default()
    };
    let mut kvs = OptimalKvs::new(cfg, false).unwrap();
    let n = 33 + 4;
    let tq = vec![Vector3::new(0.1, -0.05, 0.02); n];
    let tqd = vec![Vector3::zeros(); n];
    let mut out = KvsReference3::default();
    let mut sources = Vec::new();
    for k in 0..6 {
        let horizon = (k == 0).then(|| unit_horizon(&tq, &tqd));
        let inp = OptimalKvsInputs {
            q: out.q_d,
            qd: out.qd_d,
            horizon,
        };
        kvs.step(k, &inp, &mut out);
        sources.push(out.source);
        if k < 4 {
            // Bridged at constant (zero) velocity: the start state the plan was made from.
            assert_eq!(out.q_d, Vector3::zeros(), "step {k}");
        }
    }
    // Step 0 holds (no plan yet) and requests; 1-3 bridge to the held plan; it starts at 4.
    use ReferenceSource::{Hold, Plan, PlanExtended};
    assert_eq!(
        sources,
        [Hold, PlanExtended, PlanExtended, PlanExtended, Plan, Plan]
    );
    assert!(out.qdd_d.x > 1.0, "{:?}", out.qdd_d);
    let c = kvs.counters();
    assert_eq!((c.requests, c.plans_applied, c.fallback_steps), (1, 1, 0));
    // Fewer than N + d targets is refused.
    let short = unit_horizon(&tq[..33], &tqd[..33]);
    let inp = OptimalKvsInputs {
        q: out.q_d,
        qd: out.qd_d,
        horizon: Some(short),
    };
    kvs.step(6, &inp, &mut out);
    assert_eq!(kvs.counters().failed, 1);
}

#[test]
fn plan_lead_converges_inline_and_on_the_worker() {
    let cfg = OptimalKvsConfig {
        plan_lead_steps: 4,
        solver_time_limit: 1e3,
        ..OptimalKvsConfig::default()
    };
    for threaded in [false, true] {
        let kvs = OptimalKvs::new(cfg.clone(), threaded).unwrap();
        let (err, kvs) = run_kvs(kvs, 2000, true);
        let c = kvs.counters();
        assert!(err < 1e-3, "threaded {threaded}: final error {err} rad");
        assert_eq!(c.plans_applied, c.requests, "{c:?}");
        assert_eq!(c.fallback_steps, 0, "{c:?}");
    }
    let cfg = OptimalKvsConfig {
        horizon: 60,
        plan_lead_steps: 5,
        ..OptimalKvsConfig::default()
    };
    let e = cfg.validate().unwrap_err();
    assert_eq!(e.field, "kvs.optimal.plan_lead_steps");
}

/// A Cartesian horizon that is already in joint space (q_tgt = position), with a fixed model;
/// `fail_after` points it refuses to map.
struct TestMap {
    fail: bool,
}

impl HorizonMap for TestMap {
    fn map(
        &mut self,
        points: &[PredictedPoint],
        _q: &Vector3<f64>,
        _qd: &Vector3<f64>,
        q_tgt: &mut [Vector3<f64>],
        qd_tgt: &mut [Vector3<f64>],
    ) -> Option<FrozenModel> {
        if self.fail {
            return None;
        }
        for ((p, q), qd) in points.iter().zip(q_tgt).zip(qd_tgt) {
            *q = p.position;
            *qd = p.velocity;
        }
        Some(FrozenModel {
            m: Matrix3::from_diagonal_element(0.01),
            c: Matrix3::zeros(),
            g: Vector3::zeros(),
        })
    }
}

#[test]
fn cartesian_horizons_are_mapped_where_the_qp_runs() {
    let cfg = OptimalKvsConfig {
        plan_lead_steps: 2,
        solver_time_limit: 1e3,
        ..OptimalKvsConfig::default()
    };
    let v_t = Vector3::new(0.5, -0.3, 0.2);
    let q_t0 = Vector3::new(0.8, 0.4, -0.3);
    let target = |k: i64| q_t0 + v_t * (k as f64 * 0.001);
    for (threaded, fail) in [(false, false), (true, false), (false, true), (true, true)] {
        let mut kvs =
            OptimalKvs::with_map(cfg.clone(), threaded, Box::new(TestMap { fail })).unwrap();
        let mut pts = [PredictedPoint::default(); 35];
        let mut out = KvsReference3::default();
        for k in 0..1000i64 {
            let new_period = k % 33 == 0;
            if new_period {
                for (i, p) in pts.iter_mut().enumerate() {
                    p.position = target(k + 1 + i as i64);
                    p.velocity = v_t;
                }
            }
            kvs.step_points(
                k,
                out.q_d,
                out.qd_d,
                new_period.then_some(&pts[..]),
                &mut out,
            );
            while threaded && new_period && kvs.plan_pending() && !kvs.plan_ready() {
                std::thread::sleep(std::time::Duration::from_micros(100));
            }
        }
        let c = kvs.counters();
        assert_eq!(c.requests, 31, "{c:?}");
        if fail {
            // No plan and no targets: counted as unmapped (not a QP failure), the law holds.
            assert_eq!((c.unmapped, c.failed, c.plans_applied), (31, 0, 0), "{c:?}");
            assert_eq!(out.source, ReferenceSource::Hold);
        } else {
            assert_eq!((c.unmapped, c.plans_applied), (0, 31), "{c:?}");
            let err = (out.q_d - target(999)).norm();
            assert!(err < 1e-3, "threaded {threaded}: error {err}");
        }
    }
}

#[test]
fn a_lean_plan_over_v_max_is_solved_again_with_the_velocity_rows() {
    // Far target, v_max low enough to bind: the lean plan exceeds it, the full one does not.
    let cfg = OptimalKvsConfig {
        v_max: [3.0; 3],
        ..OptimalKvsConfig::default()
    };
    let pr = problem(&cfg, Vector3::new(2.0, -1.5, 1.0), Vector3::zeros());
    let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
    let mut lean = QpPlan::default();
    qp.solve_form(&pr, true, &mut lean);
    let peak = |p: &QpPlan| (0..cfg.horizon).fold(0.0f64, |m, j| m.max(p.qd[j].amax()));
    assert!(peak(&lean) > 3.5, "lean peak {}", peak(&lean));
    let mut plan = QpPlan::default();
    qp.solve(&pr, &mut plan);
    assert_eq!(plan.status, PlanStatus::Solved);
    assert!(plan.velocity_rows);
    assert!(peak(&plan) <= 3.0 * (1.0 + 1e-5), "peak {}", peak(&plan));
    // Iterations of both solves are reported.
    assert!(
        plan.iterations > lean.iterations,
        "{} vs {}",
        plan.iterations,
        lean.iterations
    );
}

/// Waits (at most 5 s) until the worker's plan is ready; with `only_if_pending`, returns at
/// once when no plan was requested. The worker has no completion signal for tests to block on.
fn wait_for_worker_plan(kvs: &OptimalKvs, only_if_pending: bool) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while (!only_if_pending || kvs.plan_pending())
        && !kvs.plan_ready()
        && std::time::Instant::now() < deadline
    {
        std::thread::sleep(std::time::Duration::from_micros(100));
    }
}
