//! Constrained optimal KVS, paper eq 10-13, for J1-J3.
//!
//! At the start of each vision period k the VSDC prediction of the target, converted to joint
//! coordinates (`q_tgt`, `qd_tgt` for the N control steps of the period), defines the QP
//!
//! ```text
//! min  sum_{i=1..N} e_i' S e_i + lambda e_N' S e_N,   e_i = [q_d(i) - q_tgt(i); qd_d(i) - qd_tgt(i)]
//! s.t. [q_d; qd_d](i) = [I T I; 0 I] [q_d; qd_d](i-1) + [T^2/2 I; T I] qdd_d(i-1)   (eq 11)
//!      -v_max <= qd_d(i) <= v_max
//!      -tau_max <= M qdd_d(i) + C qd_d(i) + G <= tau_max   (eq 12, M, C, G frozen at kN)
//! ```
//!
//! with `S = diag(I, mu I)`, plus (`jerk_weight` w > 0, an addition to the paper's cost)
//! `w sum_i |qdd_d(i) - qdd_d(i - 1)|^2` with qdd_d(-1) the running plan's acceleration at the
//! start step, so plans neither reverse their acceleration in one step nor jump at a plan
//! switch (the Fig 12 torque excess came from there). Formulation: sparse, with the states as
//! the only variables (6N variables, 3N equalities, 12N inequalities, banded KKT system; qdd_d
//! is the velocity difference) rather than condensed (3N variables but a dense 6N x 3N
//! constraint block, measured ~6.6 ms in clarabel for N = 33) or sparse with states and
//! accelerations (9N variables, 6N equalities: measured the same 3.1-3.4 ms median as this one
//! before the settings below, so the smaller form is kept). The CSC structure is built once
//! (with the jerk term P is pentadiagonal per axis, else diagonal); each solve only overwrites
//! numeric values (`update_A/q/b`), so clarabel reuses its symbolic factorisation. The torque
//! row of step j uses the velocity at the start of step j.
//!
//! The 6N velocity-limit rows are dropped when they provably cannot bind (the torque rows bound
//! the acceleration, hence the velocity reachable within the horizon; see
//! `velocity_rows_redundant`): a second structure without them, with its own solver, takes
//! those problems. With the drives' 418.9 rad/s (Fig 12) that is every problem; it saves ~18 %
//! of the work per solve.
//!
//! [`OptimalKvs`] is the 1 kHz side: it hands problems to a worker thread over a crossbeam
//! channel (never waiting), applies the returned batch plan with the state feedback of eq 13, and
//! falls back explicitly, counting each case, when a plan fails, is infeasible or late.

use std::thread::JoinHandle;
use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::vsdc::PredictedPoint;

/// Largest horizon the fixed-size request/plan buffers hold (N = 33 at 1 kHz / 30 Hz).
pub const MAX_HORIZON: usize = 64;

/// Weights, limits and fallback gains of the optimal KVS (J1-J3, motor side).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimalKvsConfig {
    /// N: control steps per vision period.
    pub horizon: usize,
    /// T: control period [s].
    pub dt: f64,
    /// lambda: extra weight on the terminal error.
    pub lambda: f64,
    /// mu: weight of the velocity error relative to the position error [s^2]; > 0 so the
    /// Hessian is positive definite.
    pub mu: f64,
    /// v_max per joint [rad/s].
    pub v_max: [f64; 3],
    /// tau_max per joint [Nm]: the motor torque limits.
    pub tau_max: [f64; 3],
    /// Share of tau_max kept out of the QP's torque rows (0 <= share < 1): the plan's eq 12
    /// estimate stays within (1 - share) tau_max, leaving the rest for what eq 12 does not see
    /// (the eq 13 feedback, the RDC robust term, friction, the frozen and simplified M, C, G).
    pub tau_reserve: f64,
    /// Weight of the acceleration change between steps, sum (qdd_d(i) - qdd_d(i - 1))^2, with
    /// qdd_d(-1) the running plan's acceleration at the start step [s^4]. 0: the paper's cost.
    /// A plan that reverses its acceleration in one step (both sides at the eq 12 bound) excites
    /// what eq 12 does not model (joint flexibility), and the eq 13 feedback then adds its
    /// correction on top of a plan already at the limit.
    pub jerk_weight: f64,
    /// Eq 13 state feedback: qdd_d += kp (q_db - q) + kd (qd_db - qd) [1/s^2, 1/s].
    pub feedback_kp: [f64; 3],
    pub feedback_kd: [f64; 3],
    /// d: a plan requested at step k starts at step k + d, from the reference state the current
    /// plan reaches there, with the targets of steps k + d + 1 ..= k + d + N. In real time the
    /// worker's answer takes 1-4 ms; with d = 0 the steps before it arrives ran without the
    /// new plan's acceleration, a velocity deficit the weak eq 13 feedback never made up (the
    /// arm fell ~17 motor rad behind q_d on J2 in the Fig 12 bench). Inline solves hold the plan
    /// until k + d too, so lockstep runs see the real-time timing.
    pub plan_lead_steps: usize,
    /// A plan that arrives more than this many steps after its start is late and discarded.
    pub max_plan_delay_steps: usize,
    /// Past the end of a plan, the plan is extended at constant velocity for this many steps
    /// before falling back to the joint-space servo.
    pub max_plan_extension_steps: usize,
    /// Fallback joint servo: qd_d = qd_tgt + k_safe (q_tgt - q_d), clipped to v_max [1/s].
    pub fallback_gain: [f64; 3],
    /// Solver wall-time limit [s]; a plan past it is reported as late.
    pub solver_time_limit: f64,
    /// Solver iteration limit.
    pub solver_max_iter: u32,
    /// Solver duality-gap and feasibility tolerance.
    pub solver_tolerance: f64,
}

impl Default for OptimalKvsConfig {
    fn default() -> Self {
        Self {
            horizon: 33,
            dt: 0.001,
            lambda: 10.0,
            mu: 0.001,
            v_max: [30.0; 3],
            tau_max: [4.0, 4.0, 2.0],
            tau_reserve: 0.0,
            jerk_weight: 0.0,
            feedback_kp: [400.0; 3],
            feedback_kd: [40.0; 3],
            plan_lead_steps: 0,
            max_plan_delay_steps: 10,
            max_plan_extension_steps: 33,
            fallback_gain: [2.0; 3],
            solver_time_limit: 0.02,
            solver_max_iter: 50,
            solver_tolerance: 1e-6,
        }
    }
}

impl OptimalKvsConfig {
    /// Check every field; the error names the offending one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::new(
                    name,
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        let nonneg = |name: &'static str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ConfigError::new(
                    name,
                    format!("must be finite and >= 0, got {v}"),
                ))
            }
        };
        if self.horizon < 2 || self.horizon > MAX_HORIZON {
            return Err(ConfigError::new(
                "kvs.optimal.horizon",
                format!("must be in 2..={MAX_HORIZON}, got {}", self.horizon),
            ));
        }
        if self.horizon + self.plan_lead_steps > MAX_HORIZON {
            return Err(ConfigError::new(
                "kvs.optimal.plan_lead_steps",
                format!(
                    "horizon + plan_lead_steps must be <= {MAX_HORIZON}, got {} + {}",
                    self.horizon, self.plan_lead_steps
                ),
            ));
        }
        pos("kvs.optimal.dt", self.dt)?;
        nonneg("kvs.optimal.lambda", self.lambda)?;
        pos("kvs.optimal.mu", self.mu)?;
        for v in self.v_max {
            pos("kvs.optimal.v_max", v)?;
        }
        for v in self.tau_max {
            pos("kvs.optimal.tau_max", v)?;
        }
        if !(self.tau_reserve.is_finite() && (0.0..1.0).contains(&self.tau_reserve)) {
            return Err(ConfigError::new(
                "kvs.optimal.tau_reserve",
                format!("must be in [0, 1), got {}", self.tau_reserve),
            ));
        }
        nonneg("kvs.optimal.jerk_weight", self.jerk_weight)?;
        for v in self.feedback_kp {
            nonneg("kvs.optimal.feedback_kp", v)?;
        }
        for v in self.feedback_kd {
            nonneg("kvs.optimal.feedback_kd", v)?;
        }
        for v in self.fallback_gain {
            pos("kvs.optimal.fallback_gain", v)?;
        }
        pos("kvs.optimal.solver_time_limit", self.solver_time_limit)?;
        pos("kvs.optimal.solver_tolerance", self.solver_tolerance)?;
        if self.solver_max_iter == 0 {
            return Err(ConfigError::new(
                "kvs.optimal.solver_max_iter",
                "must be > 0".into(),
            ));
        }
        Ok(())
    }
}

/// One QP instance: initial reference state, targets for steps 1..=N, frozen dynamics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpProblem {
    pub id: u64,
    pub n: usize,
    pub q0: Vector3<f64>,
    pub qd0: Vector3<f64>,
    /// The running plan's acceleration at the start step (the jerk term's qdd_d(-1)).
    pub qdd0: Vector3<f64>,
    /// q_tgt(i), qd_tgt(i) for i = 1..=n at index i - 1.
    pub q_tgt: [Vector3<f64>; MAX_HORIZON],
    pub qd_tgt: [Vector3<f64>; MAX_HORIZON],
    /// M(kN), C(kN), G(kN) of the simplified J1-J3 model (motor side).
    pub m: Matrix3<f64>,
    pub c: Matrix3<f64>,
    pub g: Vector3<f64>,
    /// Step at which x_0 = (q0, qd0) applies (echoed in the plan).
    pub start: i64,
    /// The targets and M, C, G are still to be made from `points` by the [`HorizonMap`]
    /// (where the QP is solved, off the 1 kHz thread), at the measured `q_meas`, `qd_meas`.
    pub mapped: bool,
    pub points: [PredictedPoint; MAX_HORIZON],
    pub q_meas: Vector3<f64>,
    pub qd_meas: Vector3<f64>,
}

impl Default for QpProblem {
    fn default() -> Self {
        Self {
            id: 0,
            n: 0,
            q0: Vector3::zeros(),
            qd0: Vector3::zeros(),
            qdd0: Vector3::zeros(),
            q_tgt: [Vector3::zeros(); MAX_HORIZON],
            qd_tgt: [Vector3::zeros(); MAX_HORIZON],
            m: Matrix3::identity(),
            c: Matrix3::zeros(),
            g: Vector3::zeros(),
            start: 0,
            mapped: false,
            points: [PredictedPoint::default(); MAX_HORIZON],
            q_meas: Vector3::zeros(),
            qd_meas: Vector3::zeros(),
        }
    }
}

/// M, C, G of the simplified J1-J3 model frozen at the start of a vision period (eq 12).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrozenModel {
    pub m: Matrix3<f64>,
    pub c: Matrix3<f64>,
    pub g: Vector3<f64>,
}

/// Turns the VSDC's Cartesian prediction into the QP's joint-space targets and frozen model.
/// It runs where the QP runs (the worker thread, or inline in lockstep): N inverse kinematics
/// and Jacobian solves per vision period were the slowest 3 % of the 1 kHz cycles.
pub trait HorizonMap: Send {
    /// `points[i]` is the target at step start + 1 + i; writes q_tgt, qd_tgt for the same steps
    /// and returns M, C, G at the measured J1-J3 state, or None when a point cannot be mapped.
    fn map(
        &mut self,
        points: &[PredictedPoint],
        q: &Vector3<f64>,
        qd: &Vector3<f64>,
        q_tgt: &mut [Vector3<f64>],
        qd_tgt: &mut [Vector3<f64>],
    ) -> Option<FrozenModel>;
}

/// Outcome of one solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum PlanStatus {
    #[default]
    Solved,
    Infeasible,
    /// Iteration or time limit, numerical trouble, or bad input.
    Failed,
    /// The Cartesian horizon had a point the arm IK could not map (out of reach, singular).
    Unmapped,
}

/// Batch solution: x_i = (q[i-1], qd[i-1]) for i = 1..=n; qdd[j] acts from step j to j + 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpPlan {
    pub id: u64,
    pub n: usize,
    pub status: PlanStatus,
    pub q: [Vector3<f64>; MAX_HORIZON],
    pub qd: [Vector3<f64>; MAX_HORIZON],
    pub qdd: [Vector3<f64>; MAX_HORIZON],
    /// Wall time of update + solve [s] (0 for the inline backend in lockstep runs is not forced;
    /// it is diagnostics only and never feeds the control law).
    pub solve_time: f64,
    pub iterations: u32,
    /// The velocity-limit rows were in the QP (false: provably inactive, dropped).
    pub velocity_rows: bool,
    /// Step of x_0 and x_0 itself (the reference state the plan starts from).
    pub start: i64,
    pub q0: Vector3<f64>,
    pub qd0: Vector3<f64>,
    /// The joint targets the plan was made for (steps start + 1 ..= start + n), for the
    /// fallback servo; false when the horizon could not be mapped to joint space.
    pub targets_valid: bool,
    pub q_tgt: [Vector3<f64>; MAX_HORIZON],
    pub qd_tgt: [Vector3<f64>; MAX_HORIZON],
}

impl Default for QpPlan {
    fn default() -> Self {
        Self {
            id: 0,
            n: 0,
            status: PlanStatus::Failed,
            q: [Vector3::zeros(); MAX_HORIZON],
            qd: [Vector3::zeros(); MAX_HORIZON],
            qdd: [Vector3::zeros(); MAX_HORIZON],
            solve_time: 0.0,
            iterations: 0,
            velocity_rows: true,
            start: 0,
            q0: Vector3::zeros(),
            qd0: Vector3::zeros(),
            targets_valid: false,
            q_tgt: [Vector3::zeros(); MAX_HORIZON],
            qd_tgt: [Vector3::zeros(); MAX_HORIZON],
        }
    }
}

/// The QP with its preallocated sparse structure and clarabel solver.
pub struct OptimalKvsQp {
    cfg: OptimalKvsConfig,
    n: usize,
    p: CscMatrix<f64>,
    qv: Vec<f64>,
    /// With the velocity-limit rows, and without them for problems where they cannot bind.
    full: QpForm,
    lean: QpForm,
    /// Apply `cfg.solver_time_limit` (worker). Off for inline/lockstep solves, whose result
    /// must not depend on how loaded the machine is.
    time_limited: bool,
}

/// Constraint rows of one formulation and the clarabel solver that owns its factorisation.
struct QpForm {
    /// The 6N velocity-limit rows are present.
    vel: bool,
    a: CscMatrix<f64>,
    b: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
    solver: Option<DefaultSolver<f64>>,
}

impl QpForm {
    fn new(n: usize, t: f64, vel: bool) -> Self {
        let nvar = STAGE * n;
        let nineq = if vel { 12 * n } else { 6 * n };
        let mut colptr = Vec::with_capacity(nvar + 1);
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        colptr.push(0);
        let mut col = 0usize;
        OptimalKvsQp::emit(
            n,
            vel,
            t,
            &Matrix3::identity(),
            &Matrix3::zeros(),
            |c, r, v| {
                while col < c {
                    colptr.push(rowval.len());
                    col += 1;
                }
                rowval.push(r);
                nzval.push(v);
            },
        );
        while colptr.len() < nvar + 1 {
            colptr.push(rowval.len());
        }
        let a = CscMatrix::new(3 * n + nineq, nvar, colptr, rowval, nzval);
        debug_assert!(a.check_format().is_ok());
        Self {
            vel,
            b: vec![0.0; a.m],
            a,
            cones: vec![
                SupportedConeT::ZeroConeT(3 * n),
                SupportedConeT::NonnegativeConeT(nineq),
            ],
            solver: None,
        }
    }
}

// Variable layout per stage j in 0..N: [q_{j+1} (3), qd_{j+1} (3)] at 6 j. The acceleration is
// not a variable: qdd_d(j) = (qd_{j+1} - qd_j) / T, which with the trapezoid position update
// q_{j+1} = q_j + T (qd_j + qd_{j+1}) / 2 is exactly the double integrator of eq 11.
const STAGE: usize = 6;

impl OptimalKvsQp {
    /// Allocate the structure for `cfg.horizon`; the solver itself is created on the first
    /// solve so its equilibration sees real values of M and C.
    pub fn new(cfg: OptimalKvsConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let n = cfg.horizon;
        let nvar = STAGE * n;
        // P: diagonal weights S = diag(I, mu I), (1 + lambda) S on the terminal state.
        let mut pdiag = vec![0.0; nvar];
        for j in 0..n {
            let w = if j + 1 == n { 1.0 + cfg.lambda } else { 1.0 };
            for a in 0..3 {
                pdiag[STAGE * j + a] = w;
                pdiag[STAGE * j + 3 + a] = w * cfg.mu;
            }
        }
        let p = if cfg.jerk_weight > 0.0 {
            Self::jerk_hessian(n, cfg.dt, cfg.jerk_weight, &pdiag)
        } else {
            CscMatrix::new(nvar, nvar, (0..=nvar).collect(), (0..nvar).collect(), pdiag)
        };
        Ok(Self {
            n,
            p,
            qv: vec![0.0; nvar],
            full: QpForm::new(n, cfg.dt, true),
            lean: QpForm::new(n, cfg.dt, false),
            time_limited: true,
            cfg,
        })
    }

    /// The upper triangle of P with the jerk term added to the diagonal `pdiag`. With v_k the
    /// velocity variable qd_k (k = 1..=N, qd_0 fixed) the residuals are
    /// r_0 = (v_1 - qd_0) / T - qdd0 and r_j = (v_{j+1} - 2 v_j + v_{j-1}) / T, so the term
    /// couples each velocity with the two before and after it (per axis); the constant parts
    /// go into q (`fill_vectors`).
    fn jerk_hessian(n: usize, t: f64, w: f64, pdiag: &[f64]) -> CscMatrix<f64> {
        let nvar = STAGE * n;
        let vel = |k: usize, a: usize| STAGE * (k - 1) + 3 + a;
        let mut cols: Vec<std::collections::BTreeMap<usize, f64>> = (0..nvar)
            .map(|c| std::collections::BTreeMap::from([(c, pdiag[c])]))
            .collect();
        for a in 0..3 {
            for j in 0..n {
                // Coefficients of r_j on the velocity variables (k >= 1 only).
                let mut terms = [(0usize, 0.0f64); 3];
                let mut m = 0;
                for (k, c) in [(j + 1, 1.0), (j, -2.0), (j.wrapping_sub(1), 1.0)] {
                    if j == 0 && k != 1 {
                        continue;
                    }
                    if (1..=n).contains(&k) {
                        terms[m] = (vel(k, a), c / t);
                        m += 1;
                    }
                }
                for &(ra, ca) in &terms[..m] {
                    for &(rb, cb) in &terms[..m] {
                        if ra <= rb {
                            *cols[rb].entry(ra).or_insert(0.0) += w * ca * cb;
                        }
                    }
                }
            }
        }
        let mut colptr = vec![0];
        let (mut rowval, mut nzval) = (Vec::new(), Vec::new());
        for col in cols {
            for (r, v) in col {
                rowval.push(r);
                nzval.push(v);
            }
            colptr.push(rowval.len());
        }
        CscMatrix::new(nvar, nvar, colptr, rowval, nzval)
    }

    /// Same as [`OptimalKvsQp::new`], choosing whether the wall-time limit applies.
    pub fn with_time_limit(cfg: OptimalKvsConfig, time_limited: bool) -> Result<Self, ConfigError> {
        let mut qp = Self::new(cfg)?;
        qp.time_limited = time_limited;
        Ok(qp)
    }

    pub fn horizon(&self) -> usize {
        self.n
    }

    /// Emit the entries of A column by column, rows ascending within a column. Used once for the
    /// structure and on every solve for the values, so both always agree.
    ///
    /// Rows: [0, 3N) position dynamics (zero cone), [3N, 9N) velocity limits, [9N, 15N) torque
    /// limits of eq 12 written as (M / T) qd_{j+1} + (C - M / T) qd_j <= tau_max - G (and the
    /// mirrored lower bound).
    fn emit(
        n: usize,
        vel: bool,
        t: f64,
        m: &Matrix3<f64>,
        c: &Matrix3<f64>,
        mut sink: impl FnMut(usize, usize, f64),
    ) {
        let vel0 = 3 * n;
        let tau0 = if vel { 9 * n } else { 3 * n };
        let m_t = m / t;
        let c_m = c - m_t;
        for j in 0..n {
            let base = STAGE * j;
            for a in 0..3 {
                let col = base + a;
                sink(col, 3 * j + a, 1.0);
                if j + 1 < n {
                    sink(col, 3 * (j + 1) + a, -1.0);
                }
            }
            for b in 0..3 {
                let col = base + 3 + b;
                sink(col, 3 * j + b, -0.5 * t);
                if j + 1 < n {
                    sink(col, 3 * (j + 1) + b, -0.5 * t);
                }
                if vel {
                    sink(col, vel0 + 6 * j + b, 1.0);
                    sink(col, vel0 + 6 * j + 3 + b, -1.0);
                }
                for a in 0..3 {
                    sink(col, tau0 + 6 * j + a, m_t[(a, b)]);
                }
                for a in 0..3 {
                    sink(col, tau0 + 6 * j + 3 + a, -m_t[(a, b)]);
                }
                if j + 1 < n {
                    for a in 0..3 {
                        sink(col, tau0 + 6 * (j + 1) + a, c_m[(a, b)]);
                    }
                    for a in 0..3 {
                        sink(col, tau0 + 6 * (j + 1) + 3 + a, -c_m[(a, b)]);
                    }
                }
            }
        }
    }

    /// True when no velocity row can bind over the horizon, so the lean form gives the same
    /// solution. Every feasible plan obeys the torque rows, so
    /// |qdd|_inf <= |M^-1|_inf (|tau|_inf + |G|_inf + |C|_inf |qd|_inf); with V the largest
    /// |qd|_inf over the horizon, V <= |qd0|_inf + N T (k1 + k2 V), which bounds V when
    /// N T k2 < 1. The rows are dropped if that bound is below every v_max.
    fn velocity_rows_redundant(&self, pr: &QpProblem) -> bool {
        self.velocity_bound(pr)
            .is_some_and(|v_bound| self.cfg.v_max.iter().all(|v| v_bound < *v))
    }

    /// The bound V of `velocity_rows_redundant`, or None when the argument gives none.
    fn velocity_bound(&self, pr: &QpProblem) -> Option<f64> {
        let m_inv = pr.m.try_inverse()?;
        let norm = |m: &Matrix3<f64>| {
            (0..3)
                .map(|r| (0..3).map(|c| m[(r, c)].abs()).sum::<f64>())
                .fold(0.0, f64::max)
        };
        let tau = self.cfg.tau_max.iter().fold(0.0f64, |a, v| a.max(*v));
        let horizon_t = self.n as f64 * self.cfg.dt;
        let k1 = norm(&m_inv) * (tau + pr.g.amax());
        let k2 = norm(&m_inv) * norm(&pr.c);
        let shrink = 1.0 - horizon_t * k2;
        let v_bound = (pr.qd0.amax() + horizon_t * k1) / shrink;
        (shrink > 0.0 && v_bound.is_finite()).then_some(v_bound)
    }

    fn fill_vectors(&mut self, pr: &QpProblem, lean: bool) {
        let n = self.n;
        let t = self.cfg.dt;
        let lambda = self.cfg.lambda;
        let mu = self.cfg.mu;
        for j in 0..n {
            let w = if j + 1 == n { 1.0 + lambda } else { 1.0 };
            for a in 0..3 {
                self.qv[STAGE * j + a] = -w * pr.q_tgt[j][a];
                self.qv[STAGE * j + 3 + a] = -w * mu * pr.qd_tgt[j][a];
            }
        }
        if self.cfg.jerk_weight > 0.0 {
            // Linear parts of r_0 = v_1 / T - (qd0 / T + qdd0) and r_1 = ... + qd0 / T.
            let w = self.cfg.jerk_weight;
            for a in 0..3 {
                let d0 = -(pr.qd0[a] / t + pr.qdd0[a]);
                let d1 = pr.qd0[a] / t;
                self.qv[3 + a] += w * d0 / t;
                if n > 1 {
                    self.qv[3 + a] -= 2.0 * w * d1 / t;
                    self.qv[STAGE + 3 + a] += w * d1 / t;
                }
            }
        }
        let cfg = &self.cfg;
        let form = if lean { &mut self.lean } else { &mut self.full };
        form.b.iter_mut().for_each(|v| *v = 0.0);
        for a in 0..3 {
            form.b[a] = pr.q0[a] + 0.5 * t * pr.qd0[a];
        }
        let vel0 = 3 * n;
        let vel = form.vel;
        let tau0 = if vel { 9 * n } else { 3 * n };
        let first = (pr.c - pr.m / t) * pr.qd0;
        let keep = 1.0 - cfg.tau_reserve;
        for j in 0..n {
            for a in 0..3 {
                if vel {
                    form.b[vel0 + 6 * j + a] = cfg.v_max[a];
                    form.b[vel0 + 6 * j + 3 + a] = cfg.v_max[a];
                }
                let extra = if j == 0 { first[a] } else { 0.0 };
                let tau = keep * cfg.tau_max[a];
                form.b[tau0 + 6 * j + a] = tau - pr.g[a] - extra;
                form.b[tau0 + 6 * j + 3 + a] = tau + pr.g[a] + extra;
            }
        }
        let mut k = 0;
        let nz = &mut form.a.nzval;
        Self::emit(n, vel, t, &pr.m, &pr.c, |_, _, v| {
            nz[k] = v;
            k += 1;
        });
    }

    /// The solver's settings; built only with a new solver (they hold `String`s, and the 1 kHz
    /// path must not allocate).
    fn settings(cfg: &OptimalKvsConfig, time_limited: bool) -> DefaultSettings<f64> {
        DefaultSettings {
            verbose: false,
            presolve_enable: false,
            input_sparse_dropzeros: false,
            max_iter: cfg.solver_max_iter,
            time_limit: if time_limited {
                cfg.solver_time_limit
            } else {
                f64::INFINITY
            },
            // Measured on this machine (benches/qp.rs; instruction counts under callgrind, since
            // wall and CPU time swing 2x with the other builds): equilibration off (the problem
            // is already well scaled: unit weights, M / T ~ 1-10); iterative refinement off:
            // with the 1e-8 static regularisation one factorisation is accurate far beyond what
            // the plan needs, and the refinement step cost a third of the work (3.33 -> 2.17 G
            // instructions per 200 solves); tolerance 1e-6 instead of 1e-8 saves one iteration
            // (10 -> 9 median). The plan is used to ~1e-4 relative (torque rows, reference).
            max_threads: 1,
            tol_gap_abs: cfg.solver_tolerance,
            tol_gap_rel: cfg.solver_tolerance,
            tol_feas: cfg.solver_tolerance,
            equilibrate_enable: false,
            iterative_refinement_enable: false,
            ..DefaultSettings::default()
        }
    }

    /// What the worker (or the inline backend) does with a request: map the Cartesian horizon
    /// to joint targets when the request carries one (`pr.mapped`), solve, and echo the start
    /// state and the targets into the plan.
    pub fn solve_request(
        &mut self,
        pr: &mut QpProblem,
        map: Option<&mut (dyn HorizonMap + '_)>,
        out: &mut QpPlan,
    ) {
        let n = self.n;
        out.start = pr.start;
        out.q0 = pr.q0;
        out.qd0 = pr.qd0;
        out.targets_valid = false;
        if pr.mapped {
            let frozen = map.and_then(|m| {
                m.map(
                    &pr.points[..n],
                    &pr.q_meas,
                    &pr.qd_meas,
                    &mut pr.q_tgt[..n],
                    &mut pr.qd_tgt[..n],
                )
            });
            let Some(f) = frozen else {
                out.id = pr.id;
                out.n = n;
                out.iterations = 0;
                out.solve_time = 0.0;
                out.status = PlanStatus::Unmapped;
                return;
            };
            pr.m = f.m;
            pr.c = f.c;
            pr.g = f.g;
        }
        out.targets_valid = true;
        out.q_tgt[..n].copy_from_slice(&pr.q_tgt[..n]);
        out.qd_tgt[..n].copy_from_slice(&pr.qd_tgt[..n]);
        self.solve(pr, out);
    }

    /// Update the numeric data and solve; the plan is written into `out`.
    pub fn solve(&mut self, pr: &QpProblem, out: &mut QpPlan) {
        let start = Instant::now();
        out.id = pr.id;
        out.n = self.n;
        out.iterations = 0;
        let finite = pr
            .q0
            .iter()
            .chain(pr.qd0.iter())
            .chain(pr.m.iter())
            .chain(pr.c.iter())
            .chain(pr.g.iter())
            .all(|v| v.is_finite())
            && pr.q_tgt[..self.n]
                .iter()
                .chain(pr.qd_tgt[..self.n].iter())
                .all(|v| v.iter().all(|x| x.is_finite()));
        if pr.n != self.n || !finite {
            out.status = PlanStatus::Failed;
            out.solve_time = start.elapsed().as_secs_f64();
            return;
        }
        // The lean form first. Its feasible set contains the full one's, so a lean optimum
        // within v_max is the full problem's optimum too, and a lean infeasibility is the full
        // one's; only a lean plan over v_max needs the full form. Rows proven unbindable
        // (`velocity_rows_redundant`) never need it.
        self.solve_form(pr, true, out);
        let over_v_max = || {
            out.qd[..self.n]
                .iter()
                .any(|v| (0..3).any(|a| v[a].abs() > self.cfg.v_max[a]))
        };
        let retry = match out.status {
            PlanStatus::Solved => over_v_max(),
            PlanStatus::Infeasible => false,
            PlanStatus::Failed | PlanStatus::Unmapped => true,
        };
        if retry && !self.velocity_rows_redundant(pr) {
            let lean_iterations = out.iterations;
            self.solve_form(pr, false, out);
            out.iterations += lean_iterations;
        }
        out.solve_time = start.elapsed().as_secs_f64();
    }

    /// One solve of the lean (`lean`) or full form; writes status, iterations and the plan.
    fn solve_form(&mut self, pr: &QpProblem, lean: bool, out: &mut QpPlan) {
        self.fill_vectors(pr, lean);
        let form = if lean { &mut self.lean } else { &mut self.full };
        out.velocity_rows = form.vel;
        let solver = match &mut form.solver {
            Some(s) => {
                let ok = s.update_A(&form.a.nzval).is_ok()
                    && s.update_q(&self.qv).is_ok()
                    && s.update_b(&form.b).is_ok();
                if !ok {
                    out.status = PlanStatus::Failed;
                    return;
                }
                s
            }
            None => {
                let settings = Self::settings(&self.cfg, self.time_limited);
                match DefaultSolver::new(&self.p, &self.qv, &form.a, &form.b, &form.cones, settings)
                {
                    Ok(s) => form.solver.insert(s),
                    Err(_) => {
                        out.status = PlanStatus::Failed;
                        return;
                    }
                }
            }
        };
        solver.solve();
        let sol = &solver.solution;
        out.iterations = sol.iterations;
        out.status = match sol.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => PlanStatus::Solved,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                PlanStatus::Infeasible
            }
            _ => PlanStatus::Failed,
        };
        let mut qd_prev = pr.qd0;
        for j in 0..self.n {
            for a in 0..3 {
                out.q[j][a] = sol.x[STAGE * j + a];
                out.qd[j][a] = sol.x[STAGE * j + 3 + a];
            }
            out.qdd[j] = (out.qd[j] - qd_prev) / self.cfg.dt;
            qd_prev = out.qd[j];
        }
    }
}

/// Where the 1 kHz reference of this step came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ReferenceSource {
    /// Batch plan with eq 13 feedback.
    #[default]
    Plan,
    /// Past the end of the last plan: extended at constant terminal velocity (plus feedback).
    PlanExtended,
    /// No usable plan: joint-space servo on the latest targets with the safe gain.
    Fallback,
    /// Not started: holding the measured position.
    Hold,
}

/// Counters reported in the controller status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OptimalKvsCounters {
    pub requests: u64,
    pub plans_applied: u64,
    pub failed: u64,
    pub infeasible: u64,
    pub late: u64,
    /// Request dropped because the worker was still busy with the previous one.
    pub busy: u64,
    /// Control steps spent in the fallback servo.
    pub fallback_steps: u64,
    /// Requests whose horizon could not be mapped to joint space (no plan, not a QP failure).
    pub unmapped: u64,
}

/// Joint-space targets of the next vision period and the frozen model, given at the start of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HorizonInput<'a> {
    /// q_tgt(i), qd_tgt(i) for i = 1..=N.
    pub q_tgt: &'a [Vector3<f64>],
    pub qd_tgt: &'a [Vector3<f64>],
    pub m: Matrix3<f64>,
    pub c: Matrix3<f64>,
    pub g: Vector3<f64>,
}

/// Inputs of one 1 kHz step of the optimal KVS.
#[derive(Debug, Clone, Copy)]
pub struct OptimalKvsInputs<'a> {
    /// Measured J1-J3 position and velocity (motor side).
    pub q: Vector3<f64>,
    pub qd: Vector3<f64>,
    /// Present at the first step of a vision period.
    pub horizon: Option<HorizonInput<'a>>,
}

/// Reference for RDC.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KvsReference3 {
    pub q_d: Vector3<f64>,
    pub qd_d: Vector3<f64>,
    pub qdd_d: Vector3<f64>,
    /// The plan's own acceleration in `qdd_d`, before the eq 13 feedback (diagnostics: splits
    /// the RDC torque into plan, feedback and robust shares).
    pub qdd_ff: Vector3<f64>,
    /// Steps since the active plan started (N and beyond: its extension); -1 without a plan.
    pub plan_step: i64,
    pub source: ReferenceSource,
    /// Latest plan's solve time [s] (diagnostics).
    pub last_solve_time: f64,
    /// Interior-point iterations of the latest plan's solve (diagnostics).
    pub last_iterations: u32,
}

enum Backend {
    Inline {
        qp: Box<OptimalKvsQp>,
        plan: Box<QpPlan>,
        map: Option<Box<dyn HorizonMap>>,
    },
    Worker {
        tx: Option<Sender<QpProblem>>,
        rx: Option<Receiver<QpPlan>>,
        handle: Option<JoinHandle<()>>,
    },
}

/// The horizon a step hands in at the start of a vision period.
#[derive(Clone, Copy)]
enum Horizon<'a> {
    Joint(&'a HorizonInput<'a>),
    /// Cartesian prediction for steps 1 ..= N + d, mapped by the [`HorizonMap`].
    Points(&'a [PredictedPoint]),
}

/// Reference state (q_d, qd_d), feedforward acceleration and its source at one step.
type PlanPoint = (Vector3<f64>, Vector3<f64>, Vector3<f64>, ReferenceSource);

/// Time constant [s] of the velocity lag in the fallback servo and in hold.
const FALLBACK_LAG: f64 = 0.02;

/// The 1 kHz side of the optimal KVS. Allocation-free per step after [`OptimalKvs::new`].
pub struct OptimalKvs {
    cfg: OptimalKvsConfig,
    backend: Backend,
    request: Box<QpProblem>,
    plan: Box<QpPlan>,
    /// Step at which the active plan's x_0 applies; None before the first plan.
    plan_start: Option<i64>,
    /// A plan received before its start step (plan_lead_steps > 0), and that step.
    next: Box<QpPlan>,
    next_start: Option<i64>,
    /// Id of the outstanding request.
    pending: Option<u64>,
    next_id: u64,
    /// Latest targets, for the fallback servo: (start step, q_tgt, qd_tgt, n).
    tgt_start: Option<i64>,
    tgt_q: [Vector3<f64>; MAX_HORIZON],
    tgt_qd: [Vector3<f64>; MAX_HORIZON],
    /// Reference state output at the last step (continuity across sources).
    last: KvsReference3,
    started: bool,
    counters: OptimalKvsCounters,
}

impl OptimalKvs {
    /// `threaded` = true solves on a worker thread (real time); false solves inline at the
    /// request step, which makes lockstep runs repeatable. Horizons come in joint space
    /// ([`OptimalKvs::step`]).
    pub fn new(cfg: OptimalKvsConfig, threaded: bool) -> Result<Self, ConfigError> {
        Self::build(cfg, threaded, None)
    }

    /// Same, with the map that turns Cartesian horizons ([`OptimalKvs::step_points`]) into joint
    /// targets on the worker (or inline).
    pub fn with_map(
        cfg: OptimalKvsConfig,
        threaded: bool,
        map: Box<dyn HorizonMap>,
    ) -> Result<Self, ConfigError> {
        Self::build(cfg, threaded, Some(map))
    }

    fn build(
        cfg: OptimalKvsConfig,
        threaded: bool,
        map: Option<Box<dyn HorizonMap>>,
    ) -> Result<Self, ConfigError> {
        let qp = OptimalKvsQp::with_time_limit(cfg.clone(), threaded)?;
        let backend = if threaded {
            let (tx, rx_req) = bounded::<QpProblem>(1);
            let (tx_plan, rx) = bounded::<QpPlan>(1);
            let mut qp = qp;
            let mut map = map;
            let handle = std::thread::Builder::new()
                .name("kvs-qp".into())
                .spawn(move || {
                    let mut plan = Box::<QpPlan>::default();
                    for mut req in rx_req.iter() {
                        qp.solve_request(&mut req, map.as_deref_mut(), &mut plan);
                        if tx_plan.send(*plan).is_err() {
                            break;
                        }
                    }
                })
                .map_err(|e| {
                    ConfigError::new("kvs.optimal", format!("cannot spawn QP worker: {e}"))
                })?;
            Backend::Worker {
                tx: Some(tx),
                rx: Some(rx),
                handle: Some(handle),
            }
        } else {
            Backend::Inline {
                qp: Box::new(qp),
                plan: Box::default(),
                map,
            }
        };
        Ok(Self {
            cfg,
            backend,
            request: Box::default(),
            plan: Box::default(),
            plan_start: None,
            next: Box::default(),
            next_start: None,
            pending: None,
            next_id: 1,
            tgt_start: None,
            tgt_q: [Vector3::zeros(); MAX_HORIZON],
            tgt_qd: [Vector3::zeros(); MAX_HORIZON],
            last: KvsReference3::default(),
            started: false,
            counters: OptimalKvsCounters::default(),
        })
    }

    pub fn counters(&self) -> OptimalKvsCounters {
        self.counters
    }

    /// Interior-point iterations of the newest plan received (0 before the first); also in
    /// every [`KvsReference3`] as `last_iterations`.
    pub fn last_iterations(&self) -> u32 {
        self.last.last_iterations
    }

    /// Wall time of the newest plan's update + solve [s] (diagnostics only).
    pub fn last_solve_time(&self) -> f64 {
        self.last.last_solve_time
    }

    /// True when the worker has a finished plan waiting to be collected by the next step
    /// (always false inline). Lets tests and lockstep runs wait outside the 1 kHz step.
    pub fn plan_ready(&self) -> bool {
        match &self.backend {
            Backend::Worker { rx, .. } => rx.as_ref().is_some_and(|r| !r.is_empty()),
            Backend::Inline { .. } => false,
        }
    }

    /// True while a request is outstanding.
    pub fn plan_pending(&self) -> bool {
        self.pending.is_some()
    }

    pub fn config(&self) -> &OptimalKvsConfig {
        &self.cfg
    }

    /// Restart the reference at the measured state (arming).
    pub fn reset(&mut self, q: Vector3<f64>, qd: Vector3<f64>) {
        self.last = KvsReference3 {
            q_d: q,
            qd_d: qd,
            qdd_d: Vector3::zeros(),
            qdd_ff: Vector3::zeros(),
            plan_step: -1,
            source: ReferenceSource::Hold,
            last_solve_time: self.last.last_solve_time,
            last_iterations: self.last.last_iterations,
        };
        self.plan_start = None;
        self.next_start = None;
        self.pending = None;
        self.tgt_start = None;
        self.started = true;
    }

    fn accept(&mut self, plan: &QpPlan, now_step: i64) {
        if self.pending != Some(plan.id) {
            return; // stale answer to a superseded request
        }
        self.pending = None;
        let n = self.cfg.horizon;
        if plan.targets_valid {
            self.tgt_q[..n].copy_from_slice(&plan.q_tgt[..n]);
            self.tgt_qd[..n].copy_from_slice(&plan.qd_tgt[..n]);
            self.tgt_start = Some(plan.start);
        }
        if plan.status == PlanStatus::Unmapped {
            self.counters.unmapped += 1;
            return;
        }
        self.last.last_solve_time = plan.solve_time;
        self.last.last_iterations = plan.iterations;
        match plan.status {
            PlanStatus::Solved => {}
            PlanStatus::Infeasible => {
                self.counters.infeasible += 1;
                return;
            }
            PlanStatus::Failed | PlanStatus::Unmapped => {
                self.counters.failed += 1;
                return;
            }
        }
        let threaded = matches!(self.backend, Backend::Worker { .. });
        if now_step - plan.start > self.cfg.max_plan_delay_steps as i64
            || (threaded && plan.solve_time > self.cfg.solver_time_limit)
        {
            self.counters.late += 1;
            return;
        }
        self.counters.plans_applied += 1;
        if now_step >= plan.start {
            *self.plan = *plan;
            self.plan_start = Some(plan.start);
        } else {
            *self.next = *plan;
            self.next_start = Some(plan.start);
        }
    }

    /// Reference state, feedforward acceleration and source of the active plan at `step`, or
    /// None when the plan (with its extension) does not cover it.
    fn plan_state(&self, step: i64) -> Option<PlanPoint> {
        let start = self.plan_start?;
        let n = self.cfg.horizon as i64;
        let i = step - start;
        if (0..n).contains(&i) {
            let iu = i as usize;
            let (q, qd) = if iu == 0 {
                (self.plan.q0, self.plan.qd0)
            } else {
                (self.plan.q[iu - 1], self.plan.qd[iu - 1])
            };
            Some((q, qd, self.plan.qdd[iu], ReferenceSource::Plan))
        } else if i >= n && i - n <= self.cfg.max_plan_extension_steps as i64 {
            // x_N is plan.q[N - 1]; beyond it, constant terminal velocity.
            let last = self.cfg.horizon - 1;
            let extra = (i - n) as f64 * self.cfg.dt;
            Some((
                self.plan.q[last] + self.plan.qd[last] * extra,
                self.plan.qd[last],
                Vector3::zeros(),
                ReferenceSource::PlanExtended,
            ))
        } else {
            None
        }
    }

    /// One control step at step index `now_step` (1 step = `cfg.dt`); `inp.horizon` holds the
    /// joint targets of steps now + 1 ..= now + N + d.
    pub fn step(&mut self, now_step: i64, inp: &OptimalKvsInputs, out: &mut KvsReference3) {
        let h = inp.horizon.as_ref().map(Horizon::Joint);
        self.step_with(now_step, inp.q, inp.qd, h, out);
    }

    /// One control step with a Cartesian horizon (`points[i]`: target at step now + 1 + i, at
    /// least N + d of them), mapped by the [`HorizonMap`] given to [`OptimalKvs::with_map`].
    pub fn step_points(
        &mut self,
        now_step: i64,
        q: Vector3<f64>,
        qd: Vector3<f64>,
        points: Option<&[PredictedPoint]>,
        out: &mut KvsReference3,
    ) {
        self.step_with(now_step, q, qd, points.map(Horizon::Points), out);
    }

    fn step_with(
        &mut self,
        now_step: i64,
        q: Vector3<f64>,
        qd: Vector3<f64>,
        horizon: Option<Horizon>,
        out: &mut KvsReference3,
    ) {
        if !self.started {
            self.reset(q, qd);
        }
        // 1. Collect a finished plan, never waiting; start a held plan whose step has come.
        if let Backend::Worker { rx: Some(rx), .. } = &self.backend
            && let Ok(plan) = rx.try_recv()
        {
            self.accept(&plan, now_step);
        }
        if self.next_start.is_some_and(|s| s <= now_step) {
            std::mem::swap(&mut self.plan, &mut self.next);
            self.plan_start = self.next_start.take();
        }
        // 2. The reference of this step from the active plan.
        let n = self.cfg.horizon as i64;
        let (mut x_q, mut x_qd, mut u, mut source) = self.plan_state(now_step).unwrap_or((
            self.last.q_d,
            self.last.qd_d,
            Vector3::zeros(),
            ReferenceSource::Fallback,
        ));
        if source == ReferenceSource::Fallback && self.next_start.is_some() {
            // A plan waits for its start step: bridge to it at constant velocity, the same
            // extrapolation its x_0 was predicted with, so it starts without a jump.
            x_q = self.last.q_d + self.last.qd_d * self.cfg.dt;
            x_qd = self.last.qd_d;
            source = ReferenceSource::PlanExtended;
        } else if source == ReferenceSource::Fallback {
            if let Some(ts) = self.tgt_start {
                // Joint-space servo on the latest targets (the Jacobian law with J = I, since the
                // targets are already in joint coordinates), with the safe gain and v_max.
                let i = (now_step - ts).clamp(1, n) as usize;
                let beyond = (now_step - ts - n).max(0) as f64 * self.cfg.dt;
                let q_t = self.tgt_q[i - 1] + self.tgt_qd[i - 1] * beyond;
                let qd_t = self.tgt_qd[i - 1];
                let mut qd_cmd = Vector3::zeros();
                for a in 0..3 {
                    let v = qd_t[a] + self.cfg.fallback_gain[a] * (q_t[a] - self.last.q_d[a]);
                    qd_cmd[a] = v.clamp(-self.cfg.v_max[a], self.cfg.v_max[a]);
                }
                // First-order lag towards qd_cmd keeps the reference acceleration bounded.
                u = (qd_cmd - self.last.qd_d) / FALLBACK_LAG;
                x_qd = self.last.qd_d + u * self.cfg.dt;
                x_q = self.last.q_d + 0.5 * (self.last.qd_d + x_qd) * self.cfg.dt;
                self.counters.fallback_steps += 1;
            } else {
                source = ReferenceSource::Hold;
                u = -self.last.qd_d / FALLBACK_LAG;
                x_qd = self.last.qd_d + u * self.cfg.dt;
                x_q = self.last.q_d + 0.5 * (self.last.qd_d + x_qd) * self.cfg.dt;
            }
        }
        // 3. A new vision period: request the plan that starts d steps from now. Solved inline
        // with d = 0, it starts now, so this step already applies its first acceleration (the
        // old plan has run out by one step when the frame interval is N + 1 steps).
        if let Some(h) = horizon {
            self.request_plan(now_step, h, x_q, x_qd, q, qd);
            if self.plan_start == Some(now_step) {
                u = self.plan.qdd[0];
                source = ReferenceSource::Plan;
            }
        }
        // 4. Eq 13: batch feedforward plus state feedback on the measured joint state.
        let mut qdd = u;
        if matches!(
            source,
            ReferenceSource::Plan | ReferenceSource::PlanExtended
        ) {
            for a in 0..3 {
                qdd[a] += self.cfg.feedback_kp[a] * (x_q[a] - q[a])
                    + self.cfg.feedback_kd[a] * (x_qd[a] - qd[a]);
            }
        }
        out.q_d = x_q;
        out.qd_d = x_qd;
        out.qdd_d = qdd;
        out.qdd_ff = u;
        out.plan_step = self.plan_start.map_or(-1, |s| now_step - s);
        out.source = source;
        out.last_solve_time = self.last.last_solve_time;
        out.last_iterations = self.last.last_iterations;
        self.last = *out;
    }

    fn request_plan(
        &mut self,
        now_step: i64,
        h: Horizon,
        x_q: Vector3<f64>,
        x_qd: Vector3<f64>,
        q_meas: Vector3<f64>,
        qd_meas: Vector3<f64>,
    ) {
        let n = self.cfg.horizon;
        let d = self.cfg.plan_lead_steps;
        let supplied = match h {
            Horizon::Joint(j) => j.q_tgt.len().min(j.qd_tgt.len()),
            Horizon::Points(p) => p.len(),
        };
        if supplied < n + d {
            self.counters.failed += 1;
            return;
        }
        // x_0: where the reference will be at the plan's start. The active plan (or its
        // extension) gives it exactly; otherwise constant velocity from this step's state.
        let start = now_step + d as i64;
        let (q0, qd0, qdd0) = match self.plan_state(start) {
            Some((pq, pqd, pu, _)) if d > 0 => (pq, pqd, pu),
            _ => (
                x_q + x_qd * (d as f64 * self.cfg.dt),
                x_qd,
                Vector3::zeros(),
            ),
        };
        let id = self.next_id;
        self.next_id += 1;
        let r = &mut self.request;
        r.id = id;
        r.n = n;
        r.start = start;
        r.q0 = q0;
        r.qd0 = qd0;
        r.qdd0 = qdd0;
        r.q_meas = q_meas;
        r.qd_meas = qd_meas;
        match h {
            Horizon::Joint(j) => {
                r.mapped = false;
                r.q_tgt[..n].copy_from_slice(&j.q_tgt[d..d + n]);
                r.qd_tgt[..n].copy_from_slice(&j.qd_tgt[d..d + n]);
                r.m = j.m;
                r.c = j.c;
                r.g = j.g;
            }
            Horizon::Points(p) => {
                r.mapped = true;
                r.points[..n].copy_from_slice(&p[d..d + n]);
            }
        }
        self.counters.requests += 1;
        match &mut self.backend {
            Backend::Inline { qp, plan, map } => {
                qp.solve_request(&mut self.request, map.as_deref_mut(), plan);
                self.pending = Some(id);
                let p = **plan;
                self.accept(&p, now_step);
            }
            Backend::Worker { tx: Some(tx), .. } => match tx.try_send(*self.request) {
                Ok(()) => self.pending = Some(id),
                Err(TrySendError::Full(_)) => self.counters.busy += 1,
                Err(TrySendError::Disconnected(_)) => self.counters.failed += 1,
            },
            Backend::Worker { tx: None, .. } => self.counters.failed += 1,
        }
    }
}

impl Drop for OptimalKvs {
    fn drop(&mut self) {
        if let Backend::Worker { tx, rx, handle } = &mut self.backend {
            // Close both channels first: a worker blocked on sending a plan nobody will read
            // must see the disconnect, or the join below would wait forever.
            tx.take();
            rx.take();
            if let Some(h) = handle.take() {
                // The worker exits once the request channel closes; its result is irrelevant.
                let _ = h.join();
            }
        }
    }
}

#[cfg(test)]
mod tests;
