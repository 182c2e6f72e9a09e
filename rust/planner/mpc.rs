//! Distributed model-predictive baseline (paper §3.2, SPEC §8), solved by sequential convex
//! programming with the Clarabel interior-point solver.
//!
//! # Model
//! Each agent plans alone from its own observation, in a frame fixed at its current position
//! (p_0 = 0, v_0 = v_i), over N steps of τ = `plan_dt`. The plant is a double integrator; what
//! the optimiser chooses, `model`, is one of:
//!
//! - `position_loop` (default): the sequence of displacement references u_k the agent will hand
//!   to its position loop (eq. 20, p̈ = K_p (u_k − p) − K_v ṗ, u_k held for τ), i.e. the planner's
//!   own output, h = u_0. The prediction is then what the drone will actually do under the
//!   SPEC §3 controller, and the eq. 11 box |u_k − p_k| ≤ h_box is a constraint of the plan.
//! - `acceleration`: the accelerations a_k (zero-order hold), the textbook double-integrator MPC
//!   of SPEC §8, whose predicted position p_r (r = `reference_step`, SPEC: the first) becomes h.
//!   This is exact only if the drone reaches p_1 in τ. Behind the SPEC §3 position loop
//!   (v_d = 0) it is not: from rest h = p_1 ≤ ½·3·τ² = 1.5 cm, the loop answers with
//!   K_p h / (K_v + K_p τ/2) ≈ 2 cm/s, the observed velocity feeds the next plan, and the fleet
//!   crawls (closed-loop test: still metres from the ring after 30 s). Hence the default.
//!
//! Either way the model is linear: per axis s_{k+1} = Φ s_k + Γ u_k for s = (p, v), and the
//! acceleration at the start of each step a_k = α_u u_k + α_p p_k + α_v v_k (for
//! `position_loop`, K_p (u_k − p_k) − K_v v_k; the limit on it binds there, where the loop's
//! acceleration is largest). Φ and Γ are computed once (exactly for `acceleration`; by a fine
//! RK4 integration of the loop for `position_loop`). Each QP keeps the states as variables tied
//! by the dynamics as equalities, so its KKT system stays sparse and banded.
//!
//! # Predictions of the others
//! The target moves at its observed velocity: P_k = (P_d − x_i) + k·τ·v_T. Neighbours move at
//! constant velocity: x̂_j,k = (x_j − x_i) + k·τ·(v_i + (v_j − v_i)). SPEC §8's pattern has the
//! neighbours broadcast their planned trajectories; the observation carries no broadcast plans
//! (it is the same local observation the PSO and a learned policy get), so a constant-velocity
//! prediction from the observed relative velocity stands in for them.
//!
//! # Cost (the PSO's distance terms on every predicted position, eq. 13, plus effort)
//! ```text
//! J = Σ_{k=1..N} [ ρ (‖p_k − P_k‖ − d_p)² + Σ_{j alive} a_ij (‖p_k − x̂_j,k‖ − d_ij)² ]
//!     + λ Σ_{k<N} ‖a_k‖² + μ Σ_k ‖u_k − ū_k‖² + W Σ slacks
//! ```
//! φ is always the square here (the QP needs it), whatever `cost.phi` says.
//!
//! # Constraints
//! ‖a_k‖ ≤ `max_accel` and ‖v_k‖ ≤ `max_speed` (second-order cones), the keep-out
//! ‖p_k − x̂_j,k‖ ≥ c from every neighbour (alive, or failed with `failed_as_obstacle`), and for
//! `position_loop` the eq. 11 box on every planned reference. All but the box are softened by
//! slacks s ≥ 0 priced W each (an exact L1 penalty), so that an agent already too fast (a gust)
//! or too close (a bad start) still gets a plan that recovers.
//!
//! # Sequential convex programming
//! The distance terms and the keep-out are not convex. Around the previous iterate p̄_k
//! (bearing n = (p̄_k − q)/‖p̄_k − q‖):
//! - ‖p − q‖ − d ≈ nᵀ(p − q) − d, whose square is convex (Gauss–Newton);
//! - ‖p − q‖ ≥ c becomes the half-space nᵀ(p − q) ≥ c, which lies inside the true feasible
//!   set (‖p − q‖ ≥ nᵀ(p − q)), so a linearised plan never violates the keep-out;
//! - a_ij is frozen at p̄_k (eq. 8 at the linearisation point);
//! - the proximal term μ‖u − ū‖² keeps each step where the linearisation holds.
//!
//! The first iterate is the constant-velocity guess (ū = the input that holds v_0): the planner
//! is stateless across calls, and the observed velocity is the previous plan's motion as
//! tracked (`last_h` adds nothing the velocity does not carry). `scp_iterations` convex QPs
//! follow; a QP that fails leaves the previous iterate in place, so the plan falls back to the
//! last good solution or, at worst, to the straight constant-velocity line. The planner never
//! panics: non-finite views give h = 0, and the solver call is additionally guarded.
//!
//! # Output
//! h through the box and h_max cap of eq. 11 without the h_min floor, as for the APF (a forced
//! minimum step would make the MPC overshoot); in 3-D planning, also above the floor clearance
//! (`sim.min_altitude`, SPEC §4), clamped on the output as for the APF. The dead-band Λ_i(0) < Λ_min ⇒ h = 0 is shared
//! with the PSO (`dead_band`, on by default).

use std::panic::{catch_unwind, AssertUnwindSafe};

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{Matrix2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::cost::{cap_displacement, in_dead_band, project};
use super::{lowest_h_z, Floor, LocalView, Planner, PlannerConfig};
use crate::error::{Error, Result};
use crate::limits::{check, check_count};
use crate::params::CostParams;
use crate::rng::Rng;

/// What the MPC optimises (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MpcModel {
    /// The displacement references handed to the eq. 20 position loop; h = u_0.
    PositionLoop,
    /// Accelerations of a double integrator; h = p_r, r = `reference_step`.
    Acceleration,
}

/// MPC settings (SPEC §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcParams {
    /// What is optimised and sent: `position_loop` references (default) or `acceleration`s.
    pub model: MpcModel,
    /// Prediction steps N of length `plan_dt` (10).
    pub horizon: usize,
    /// Acceleration bound ‖a‖, m/s² (3).
    pub max_accel: f64,
    /// Speed bound ‖v‖, m/s (1).
    pub max_speed: f64,
    /// Control-effort weight λ on ‖a_k‖², per (m/s²)² (0.05).
    pub effort_weight: f64,
    /// Proximal weight μ on ‖u_k − ū_k‖² between SCP iterates, per input unit² (0.1).
    pub trust_weight: f64,
    /// Price W of the keep-out, speed and acceleration slacks, per m, m/s or m/s² (1000).
    pub slack_weight: f64,
    /// Convex subproblems per plan (3).
    pub scp_iterations: usize,
    /// `acceleration` model: which predicted position becomes h, 1..=horizon (SPEC: 1).
    pub reference_step: usize,
    /// `position_loop` model: the loop's K_p, 1/s² (SPEC §3: ω_p² = 4), and K_v, 1/s
    /// (2ζω_p = 3.2). Not configurable: taken from the env's `gains` when the planner is built
    /// (`PlannerConfig::loop_gains`), so the model cannot contradict the simulated loop.
    #[serde(skip, default = "default_loop_kp")]
    pub loop_kp: f64,
    #[serde(skip, default = "default_loop_kv")]
    pub loop_kv: f64,
    /// Interior-point iteration limit per subproblem (50).
    pub solver_max_iter: u32,
    /// Stop (h = 0) when Λ_i(0) < Λ_min, as the PSO does.
    pub dead_band: bool,
}

impl Default for MpcParams {
    fn default() -> Self {
        Self {
            model: MpcModel::PositionLoop,
            horizon: 10,
            max_accel: 3.0,
            max_speed: 1.0,
            effort_weight: 0.05,
            trust_weight: 0.1,
            slack_weight: 1000.0,
            scp_iterations: 3,
            reference_step: 1,
            loop_kp: 4.0,
            loop_kv: 3.2,
            solver_max_iter: 50,
            dead_band: true,
        }
    }
}

fn default_loop_kp() -> f64 {
    crate::params::Gains::default().kp()
}

fn default_loop_kv() -> f64 {
    crate::params::Gains::default().kv()
}

impl MpcParams {
    pub fn validate(&self) -> Result<()> {
        check_count("mpc.horizon", self.horizon)?;
        check("mpc.max_accel", self.max_accel)?;
        check("mpc.max_speed", self.max_speed)?;
        check("mpc.slack_weight", self.slack_weight)?;
        check("mpc.effort_weight", self.effort_weight)?;
        check("mpc.trust_weight", self.trust_weight)?;
        check_count("mpc.scp_iterations", self.scp_iterations)?;
        check_count("mpc.reference_step", self.reference_step)?;
        if self.reference_step > self.horizon {
            return Err(Error::config(format!(
                "mpc.reference_step = {} must be in 1..=mpc.horizon = {}",
                self.reference_step, self.horizon
            )));
        }
        check_count("mpc.solver_max_iter", self.solver_max_iter as usize)
    }
}

/// A planned trajectory, relative to the agent's current position and in its frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// The inputs u_0..u_{N−1} (references in m, or accelerations in m/s²).
    pub inputs: Vec<Vector3<f64>>,
    /// p_k − x_i for k = 1..=N, m.
    pub positions: Vec<Vector3<f64>>,
    /// v_k for k = 1..=N, m/s.
    pub velocities: Vec<Vector3<f64>>,
    /// a_k for k = 0..N−1 (at the start of each step), m/s².
    pub accelerations: Vec<Vector3<f64>>,
    /// SCP subproblems that solved (0: the constant-velocity guess was kept).
    pub solved: usize,
}

/// The per-axis model: one step s⁺ = Φ s + Γ u of s = (p, v) with the input u held for τ,
/// and the acceleration at the start of the step, a = α_u u + α_p p + α_v v.
#[derive(Debug, Clone)]
struct Model {
    phi: Matrix2<f64>,
    gamma: Vector2<f64>,
    alpha: [f64; 3],
    /// The input that holds the current velocity: u = hold_p·p + hold_v·v.
    hold: [f64; 2],
}

impl Model {
    fn new(p: &MpcParams, tau: f64) -> Self {
        match p.model {
            // Zero-order-hold double integrator, exact.
            MpcModel::Acceleration => Self {
                phi: Matrix2::new(1.0, tau, 0.0, 1.0),
                gamma: Vector2::new(0.5 * tau * tau, tau),
                alpha: [1.0, 0.0, 0.0],
                hold: [0.0, 0.0],
            },
            MpcModel::PositionLoop => {
                // ṡ = [[0, 1], [−K_p, −K_v]] s + [0, K_p] u (eq. 20 with v_d = 0), integrated
                // by RK4 in 1000 substeps (error ~1e-15).
                let a = Matrix2::new(0.0, 1.0, -p.loop_kp, -p.loop_kv);
                let b = Vector2::new(0.0, p.loop_kp);
                let step = |s0: Vector2<f64>, u: f64| {
                    let dt = tau / 1000.0;
                    let f = |s: Vector2<f64>| a * s + b * u;
                    let mut s = s0;
                    for _ in 0..1000 {
                        let k1 = f(s);
                        let k2 = f(s + k1 * (dt / 2.0));
                        let k3 = f(s + k2 * (dt / 2.0));
                        let k4 = f(s + k3 * dt);
                        s += (k1 + 2.0 * k2 + 2.0 * k3 + k4) * (dt / 6.0);
                    }
                    s
                };
                Self {
                    phi: Matrix2::from_columns(&[
                        step(Vector2::new(1.0, 0.0), 0.0),
                        step(Vector2::new(0.0, 1.0), 0.0),
                    ]),
                    gamma: step(Vector2::zeros(), 1.0),
                    alpha: [p.loop_kp, -p.loop_kp, -p.loop_kv],
                    // a = 0 at the start of the step: u = p + (K_v/K_p) v.
                    hold: [1.0, p.loop_kv / p.loop_kp],
                }
            }
        }
    }
}

/// The distributed-MPC baseline planner.
#[derive(Debug, Clone)]
pub struct Mpc {
    cost: CostParams,
    planar: bool,
    dt: f64,
    params: MpcParams,
    model: Model,
    /// 3-D planning's floor clearance (`PlannerConfig::floor`).
    floor: Option<Floor>,
}

/// Someone agent i keeps a distance from: q_k = q0 + k·τ·vel.
#[derive(Debug, Clone, Copy)]
struct Other {
    q0: Vector3<f64>,
    vel: Vector3<f64>,
    desired: f64,
    /// A distance term (alive members); failed obstacles have only the keep-out.
    alive: bool,
}

/// Unit vector from q to p, or along `alt` (then +x) when they coincide.
fn bearing(p: &Vector3<f64>, q: &Vector3<f64>, alt: &Vector3<f64>) -> Vector3<f64> {
    for v in [p - q, *alt] {
        let n = v.norm();
        if n > 1e-9 {
            return v / n;
        }
    }
    Vector3::x()
}

/// A sparse QP under construction: ½zᵀPz + qᵀz subject to b − Az ∈ K.
#[derive(Debug, Default)]
struct Qp {
    p: (Vec<usize>, Vec<usize>, Vec<f64>),
    q: Vec<f64>,
    a: (Vec<usize>, Vec<usize>, Vec<f64>),
    b: Vec<f64>,
}

impl Qp {
    /// ½zᵀPz + qᵀz += w·(Σ_e J_e z_e + r0)² for the sparse row J = `entries`; P keeps its upper
    /// triangle (duplicates are summed by the CSC conversion).
    fn add_square(&mut self, entries: &[(usize, f64)], r0: f64, w: f64) {
        for &(i, ji) in entries {
            self.q[i] += 2.0 * w * r0 * ji;
            for &(j, jj) in entries {
                if i <= j {
                    self.p.0.push(i);
                    self.p.1.push(j);
                    self.p.2.push(2.0 * w * ji * jj);
                }
            }
        }
    }

    /// A constraint row b − Σ_e A_e z_e (its cone is set by the row's position).
    fn row(&mut self, entries: &[(usize, f64)], b: f64) {
        let r = self.b.len();
        for &(j, v) in entries {
            self.a.0.push(r);
            self.a.1.push(j);
            self.a.2.push(v);
        }
        self.b.push(b);
    }
}

impl Mpc {
    pub fn new(cfg: &PlannerConfig) -> Result<Self> {
        cfg.validate_shared()?;
        cfg.mpc.validate()?;
        if !(cfg.plan_dt > 0.0 && cfg.plan_dt.is_finite()) {
            return Err(Error::config(format!(
                "plan_dt = {} must be a finite number > 0",
                cfg.plan_dt
            )));
        }
        let [loop_kp, loop_kv] = cfg.loop_gains;
        for (name, v) in [("gains: K_p", loop_kp), ("gains: K_v", loop_kv)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(Error::config(format!(
                    "{name} = {v} of the position loop must be a finite number > 0"
                )));
            }
        }
        let params = MpcParams {
            loop_kp,
            loop_kv,
            ..cfg.mpc.clone()
        };
        Ok(Self {
            cost: cfg.cost.clone(),
            planar: cfg.planar,
            dt: cfg.plan_dt,
            model: Model::new(&params, cfg.plan_dt),
            params,
            floor: cfg.floor,
        })
    }

    fn dim(&self) -> usize {
        if self.planar {
            2
        } else {
            3
        }
    }

    /// p_k (k = 1..=N), v_k (k = 1..=N) and a_k (k = 0..N−1) of the inputs `u` (flat N·d).
    fn rollout(&self, v0: &Vector3<f64>, u: &[f64]) -> [Vec<Vector3<f64>>; 3] {
        let (n, d, m) = (self.params.horizon, self.dim(), &self.model);
        let mut out = [
            vec![Vector3::zeros(); n],
            vec![Vector3::zeros(); n],
            vec![Vector3::zeros(); n],
        ];
        for a in 0..d {
            let mut s = Vector2::new(0.0, v0[a]);
            for k in 0..n {
                let uk = u[k * d + a];
                out[2][k][a] = m.alpha[0] * uk + m.alpha[1] * s[0] + m.alpha[2] * s[1];
                s = m.phi * s + m.gamma * uk;
                out[0][k][a] = s[0];
                out[1][k][a] = s[1];
            }
        }
        out
    }

    /// The constant-velocity guess: the inputs that hold v_0 (a = 0 at every step start).
    fn hold_velocity(&self, v0: &Vector3<f64>) -> Vec<f64> {
        let (n, d, m) = (self.params.horizon, self.dim(), &self.model);
        let mut u = vec![0.0; n * d];
        for a in 0..d {
            let mut s = Vector2::new(0.0, v0[a]);
            for k in 0..n {
                let uk = m.hold[0] * s[0] + m.hold[1] * s[1];
                u[k * d + a] = uk;
                s = m.phi * s + m.gamma * uk;
            }
        }
        u
    }

    /// The planned trajectory for this view (SCP, see the module doc).
    pub fn predict(&self, view: &LocalView) -> Prediction {
        let d = self.dim();
        let v0 = project(&view.velocity, self.planar);
        let range2 = self.cost.neighbour_range * self.cost.neighbour_range;
        let others: Vec<Other> = view
            .neighbours
            .iter()
            .filter(|nb| nb.alive || self.cost.failed_as_obstacle)
            .filter_map(|nb| {
                let q0 = project(&nb.rel_pos, self.planar);
                // Eq. 1 range (defensive, as in the cost).
                (q0.norm_squared() <= range2).then(|| Other {
                    q0,
                    vel: project(&(view.velocity + nb.rel_vel), self.planar),
                    desired: nb.desired,
                    alive: nb.alive,
                })
            })
            .collect();

        let mut u = self.hold_velocity(&v0);
        let mut solved = 0;
        for _ in 0..self.params.scp_iterations {
            match self.solve_subproblem(view, &v0, &others, &u) {
                Some(next) => {
                    u = next;
                    solved += 1;
                }
                None => break,
            }
        }
        let [positions, velocities, accelerations] = self.rollout(&v0, &u);
        let inputs = u
            .chunks(d)
            .map(|c| Vector3::new(c[0], c[1], if d == 3 { c[2] } else { 0.0 }))
            .collect();
        Prediction {
            inputs,
            positions,
            velocities,
            accelerations,
            solved,
        }
    }

    /// One convex QP around the inputs `u_bar`; `None` if it does not solve.
    fn solve_subproblem(
        &self,
        view: &LocalView,
        v0: &Vector3<f64>,
        others: &[Other],
        u_bar: &[f64],
    ) -> Option<Vec<f64>> {
        let (n, d, m) = (self.params.horizon, self.dim(), others.len());
        let (p, md) = (&self.params, &self.model);
        let tau = self.dt;
        let na = n * d;
        // Variables: u_k (k < N), p_k and v_k (k = 1..=N), then the slacks.
        let iu = |k: usize, a: usize| k * d + a;
        let ip = |k: usize, a: usize| na + (k - 1) * d + a;
        let iv = |k: usize, a: usize| 2 * na + (k - 1) * d + a;
        let keep = |k: usize, j: usize| 3 * na + (k - 1) * m + j;
        let speed = |k: usize| 3 * na + n * m + (k - 1);
        let accel = |k: usize| 3 * na + n * m + n + k;
        let n_var = 3 * na + n * m + 2 * n;
        let [p_bar, _, _] = self.rollout(v0, u_bar);
        let target0 = project(&view.to_target, self.planar);
        let target_vel = project(&view.target_velocity, self.planar);

        let mut qp = Qp {
            q: vec![0.0; n_var],
            ..Qp::default()
        };
        let mut e: Vec<(usize, f64)> = Vec::with_capacity(8);

        // Cost: the distance terms on every predicted position (Gauss–Newton, module doc).
        for k in 1..=n {
            let kt = k as f64 * tau;
            let pb = p_bar[k - 1];
            let mut terms = Vec::with_capacity(m + 1);
            terms.push((
                target0 + target_vel * kt,
                view.target_distance,
                self.cost.rho,
            ));
            for o in others.iter().filter(|o| o.alive) {
                let q = o.q0 + o.vel * kt;
                let a_ij = 1.0 + ((self.cost.c - (pb - q).norm()) / self.cost.sigma).exp();
                terms.push((q, o.desired, a_ij));
            }
            for (q, dist, w) in terms {
                let nv = bearing(&pb, &q, &-q);
                e.clear();
                e.extend((0..d).map(|a| (ip(k, a), nv[a])));
                qp.add_square(&e, -nv.dot(&q) - dist, w);
            }
        }
        // Effort λ‖a_k‖², a_k = α_u u_k + α_p p_k + α_v v_k (p_0 = 0 and v_0 are data).
        for k in 0..n {
            for a in 0..d {
                e.clear();
                e.push((iu(k, a), md.alpha[0]));
                let mut r0 = 0.0;
                if k == 0 {
                    r0 = md.alpha[2] * v0[a];
                } else {
                    e.push((ip(k, a), md.alpha[1]));
                    e.push((iv(k, a), md.alpha[2]));
                }
                e.retain(|&(_, v)| v != 0.0);
                qp.add_square(&e, r0, p.effort_weight);
            }
        }
        // Proximal μ‖u − ū‖².
        for (i, ub) in u_bar.iter().enumerate() {
            qp.add_square(&[(i, 1.0)], -ub, p.trust_weight);
        }
        // Slack prices.
        for s in 3 * na..n_var {
            qp.q[s] += p.slack_weight;
        }

        // Dynamics (zero cone): s_{k+1} − Φ s_k − Γ u_k = 0 per axis.
        for k in 0..n {
            for a in 0..d {
                for r in 0..2 {
                    e.clear();
                    e.push((if r == 0 { ip(k + 1, a) } else { iv(k + 1, a) }, 1.0));
                    e.push((iu(k, a), -md.gamma[r]));
                    let b = if k == 0 {
                        md.phi[(r, 1)] * v0[a]
                    } else {
                        e.push((ip(k, a), -md.phi[(r, 0)]));
                        e.push((iv(k, a), -md.phi[(r, 1)]));
                        0.0
                    };
                    e.retain(|&(_, v)| v != 0.0);
                    qp.row(&e, b);
                }
            }
        }
        let n_zero = qp.b.len();
        // Keep-out half-spaces nᵀ(p_k − q) + s ≥ c, i.e. −nᵀp_k − s ≤ −nᵀq − c.
        for k in 1..=n {
            let kt = k as f64 * tau;
            for (j, o) in others.iter().enumerate() {
                let q = o.q0 + o.vel * kt;
                let nv = bearing(&p_bar[k - 1], &q, &-q);
                e.clear();
                e.extend((0..d).map(|a| (ip(k, a), -nv[a])));
                e.push((keep(k, j), -1.0));
                qp.row(&e, -nv.dot(&q) - self.cost.c);
            }
        }
        // Eq. 11 box on every planned reference of the position loop: |u_k − p_k| ≤ h_box
        // (for h_z in 3-D, h_max: the norm cap is its bound, SPEC §4).
        if p.model == MpcModel::PositionLoop {
            for k in 0..n {
                for a in 0..d {
                    let half = if a == 2 {
                        self.cost.h_max
                    } else {
                        self.cost.h_box
                    };
                    for sign in [1.0, -1.0] {
                        e.clear();
                        e.push((iu(k, a), sign));
                        if k > 0 {
                            e.push((ip(k, a), -sign));
                        }
                        qp.row(&e, half);
                    }
                }
            }
        }
        // Slacks ≥ 0.
        for s in 3 * na..n_var {
            qp.row(&[(s, -1.0)], 0.0);
        }
        let n_nonneg = qp.b.len() - n_zero;
        // ‖a_k‖ ≤ max_accel + s and ‖v_k‖ ≤ max_speed + s (second-order cones).
        for k in 0..n {
            qp.row(&[(accel(k), -1.0)], p.max_accel);
            for a in 0..d {
                e.clear();
                e.push((iu(k, a), -md.alpha[0]));
                let b = if k == 0 {
                    md.alpha[2] * v0[a]
                } else {
                    e.push((ip(k, a), -md.alpha[1]));
                    e.push((iv(k, a), -md.alpha[2]));
                    0.0
                };
                e.retain(|&(_, v)| v != 0.0);
                qp.row(&e, b);
            }
        }
        for k in 1..=n {
            qp.row(&[(speed(k), -1.0)], p.max_speed);
            for a in 0..d {
                qp.row(&[(iv(k, a), -1.0)], 0.0);
            }
        }

        if !(qp.q.iter().chain(&qp.b).chain(&qp.p.2).chain(&qp.a.2)).all(|x| x.is_finite()) {
            return None;
        }
        let m_rows = qp.b.len();
        let p_mat = CscMatrix::new_from_triplets(n_var, n_var, qp.p.0, qp.p.1, qp.p.2);
        let a_mat = CscMatrix::new_from_triplets(m_rows, n_var, qp.a.0, qp.a.1, qp.a.2);
        let mut cones = vec![
            SupportedConeT::ZeroConeT(n_zero),
            SupportedConeT::NonnegativeConeT(n_nonneg),
        ];
        cones.extend((0..2 * n).map(|_| SupportedConeT::SecondOrderConeT(d + 1)));
        // 1e-5 is ample for a subproblem the next SCP iteration re-linearises anyway, and
        // iterative refinement of the KKT solves was a third of the solve time; over the 20k
        // subproblems of the closed-loop statistics every one still reported `Solved`.
        let settings = DefaultSettings {
            verbose: false,
            max_iter: p.solver_max_iter,
            max_threads: 1,
            tol_gap_abs: 1e-5,
            tol_gap_rel: 1e-5,
            tol_feas: 1e-5,
            iterative_refinement_enable: false,
            ..DefaultSettings::default()
        };
        let (q, b) = (qp.q, qp.b);
        // Clarabel reports failures through its status; the unwind guard is only a last line
        // of defence so that a solver bug can never take the environment down.
        let x = catch_unwind(AssertUnwindSafe(|| {
            let mut solver = DefaultSolver::new(&p_mat, &q, &a_mat, &b, &cones, settings).ok()?;
            solver.solve();
            matches!(
                solver.solution.status,
                SolverStatus::Solved | SolverStatus::AlmostSolved
            )
            .then(|| solver.solution.x[..na].to_vec())
        }))
        .ok()??;
        x.iter().all(|v| v.is_finite()).then_some(x)
    }
}

impl Planner for Mpc {
    fn plan(&self, view: &LocalView, _rng: &mut Rng) -> Vector3<f64> {
        let finite = |v: &Vector3<f64>| v.iter().all(|c| c.is_finite());
        let view_finite = finite(&view.to_target)
            && finite(&view.velocity)
            && finite(&view.target_velocity)
            && view.target_distance.is_finite()
            && view
                .neighbours
                .iter()
                .all(|nb| finite(&nb.rel_pos) && finite(&nb.rel_vel) && nb.desired.is_finite());
        // A non-finite view carries no usable information: hold position.
        if !view_finite {
            return Vector3::zeros();
        }
        if self.params.dead_band && in_dead_band(view, &self.cost, self.planar) {
            return Vector3::zeros();
        }
        let pred = self.predict(view);
        let h = match self.params.model {
            MpcModel::PositionLoop => pred.inputs[0],
            MpcModel::Acceleration => pred.positions[self.params.reference_step - 1],
        };
        let floor = lowest_h_z(self.floor.as_ref(), self.planar, view);
        cap_displacement(&h, &self.cost, self.planar, floor)
    }
}

#[cfg(test)]
mod tests {
    use super::super::cost::testkit::{
        config, d_ij3, neighbour, rng, run, starts, v, view, Tracking, D_P, PD,
    };
    use super::*;

    fn mpc() -> Mpc {
        Mpc::new(&config()).unwrap()
    }

    fn mpc_acceleration() -> Mpc {
        let mut cfg = config();
        cfg.mpc.model = MpcModel::Acceleration;
        Mpc::new(&cfg).unwrap()
    }

    #[test]
    fn position_loop_model_matches_a_simulation() {
        // The model's prediction against a fine (0.05 ms) Euler simulation of eq. 20 for a few
        // references held for τ each.
        let p = mpc();
        let v0 = v(0.3, -0.2);
        let refs = [v(0.2, 0.1), v(0.4, 0.0), v(0.1, -0.3)];
        let mut u = vec![0.0; 20];
        for (l, r) in refs.iter().enumerate() {
            u[2 * l] = r.x;
            u[2 * l + 1] = r.y;
        }
        let [pos, vel, _] = p.rollout(&v0, &u);
        let (mut x, mut xv) = (Vector3::zeros(), v0);
        for (k, r) in refs.iter().enumerate() {
            for _ in 0..2000 {
                let a = 4.0 * (r - x) - 3.2 * xv;
                xv += a * 5e-5;
                x += xv * 5e-5;
            }
            assert!((x - pos[k]).norm() < 1e-4, "step {k}: {x} vs {}", pos[k]);
            assert!((xv - vel[k]).norm() < 1e-4);
        }
    }

    #[test]
    fn moves_towards_the_ring_from_outside_and_inside() {
        for p in [mpc(), mpc_acceleration()] {
            // Outside, 4 m from the target along +x, at rest: towards it.
            let w = view(v(-4.0, 0.0), vec![]);
            assert_eq!(p.predict(&w).solved, 3);
            let h = p.plan(&w, &mut rng(0));
            assert!(h.x < -0.01 && h.y.abs() < 1e-6, "{h}");
            // Inside, 1 m from the target: away from it.
            let h = p.plan(&view(v(-1.0, 0.0), vec![]), &mut rng(0));
            assert!(h.x > 0.01, "{h}");
        }
        // The position loop model asks for the full box when far away...
        let h = mpc().plan(&view(v(-4.0, 0.0), vec![]), &mut rng(0));
        assert!(h.x < -0.3, "{h}");
        // ... while the acceleration model's first position from rest is ½·a·τ² ≤ 1.5 cm.
        let h = mpc_acceleration().plan(&view(v(-4.0, 0.0), vec![]), &mut rng(0));
        assert!(h.norm() <= 0.5 * 3.0 * 0.01 + 1e-6, "{h}");
        // From 2.3 m the plan ends on the ring (within the overshoot a receding horizon allows:
        // arriving sooner and braking late is cheaper than creeping in).
        for p in [mpc(), mpc_acceleration()] {
            let near = p.predict(&view(v(-2.3, 0.0), vec![]));
            let last = near.positions.last().unwrap();
            assert!(((v(2.3, 0.0) + last).norm() - D_P).abs() < 0.1, "{last}");
        }
    }

    #[test]
    fn respects_speed_and_acceleration_bounds() {
        for p in [mpc(), mpc_acceleration()] {
            let pred = p.predict(&view(v(-4.0, 3.0), vec![]));
            for a in &pred.accelerations {
                assert!(a.norm() <= 3.0 + 1e-4, "{a}");
            }
            for vel in &pred.velocities {
                assert!(vel.norm() <= 1.0 + 1e-4, "{vel}");
            }
            // Already too fast (2 m/s): feasible through the slacks, and braking.
            let mut fast = view(v(-4.0, 0.0), vec![]);
            fast.velocity = v(2.0, 0.0);
            let pred = p.predict(&fast);
            assert_eq!(pred.solved, 3);
            assert!(pred.velocities[0].norm() < 2.0);
        }
    }

    #[test]
    fn pushes_apart_agents_that_are_too_close() {
        // On the ring with a neighbour 0.3 m away along +y, both at rest.
        let w = view(v(-D_P, 0.0), vec![neighbour(v(0.0, 0.3), d_ij3(), true)]);
        for p in [mpc(), mpc_acceleration()] {
            let h = p.plan(&w, &mut rng(0));
            assert!(h.y < -1e-3, "{h}");
            let end = *p.predict(&w).positions.last().unwrap();
            assert!((end - v(0.0, 0.3)).norm() > 0.5, "{end}");
        }
    }

    #[test]
    fn keeps_out_of_a_crossing_neighbour() {
        // A neighbour 1.5 m ahead coming straight at the agent at 1 m/s while the agent heads
        // for the ring through it: every predicted position stays ≥ c = 0.5 m from it.
        let mut w = view(v(-4.0, 0.0), vec![neighbour(v(-1.5, 0.0), d_ij3(), true)]);
        w.velocity = v(-0.5, 0.0);
        w.neighbours[0].rel_vel = v(1.5, 0.0);
        for p in [mpc(), mpc_acceleration()] {
            let pred = p.predict(&w);
            assert!(pred.solved >= 1);
            for (k, pos) in pred.positions.iter().enumerate() {
                let q = v(-1.5, 0.0) + v(1.0, 0.0) * (0.1 * (k + 1) as f64);
                assert!(
                    (pos - q).norm() >= 0.5 - 1e-3,
                    "step {}: {pos} vs {q}",
                    k + 1
                );
            }
        }
    }

    #[test]
    fn failed_members_follow_eq_13() {
        // A failed member 0.3 m away is ignored unless kept as an obstacle.
        let w = view(v(-D_P, 0.0), vec![neighbour(v(0.0, 0.3), d_ij3(), false)]);
        assert_eq!(mpc().plan(&w, &mut rng(0)), Vector3::zeros());
        let mut cfg = config();
        cfg.cost.failed_as_obstacle = true;
        cfg.mpc.dead_band = false;
        let h = Mpc::new(&cfg).unwrap().plan(&w, &mut rng(0));
        assert!(h.y < -1e-3, "{h}");
    }

    #[test]
    fn never_panics_on_degenerate_inputs() {
        let mut planners = vec![mpc(), mpc_acceleration()];
        for model in [MpcModel::PositionLoop, MpcModel::Acceleration] {
            let mut cfg = config();
            cfg.mpc.dead_band = false;
            cfg.mpc.model = model;
            planners.push(Mpc::new(&cfg).unwrap());
        }
        let cases = [
            // Exactly at the target.
            view(Vector3::zeros(), vec![]),
            // A neighbour at the agent's own position.
            view(
                v(-3.0, 0.0),
                vec![neighbour(Vector3::zeros(), d_ij3(), true)],
            ),
            // Both at once, with the neighbour failed.
            view(
                Vector3::zeros(),
                vec![neighbour(Vector3::zeros(), 0.0, false)],
            ),
            // Huge speeds and distances.
            {
                let mut w = view(v(1e6, -1e6), vec![neighbour(v(0.1, 0.0), d_ij3(), true)]);
                w.velocity = v(50.0, -80.0);
                w
            },
            // Non-finite inputs.
            view(v(f64::NAN, 0.0), vec![]),
            view(
                v(-3.0, 0.0),
                vec![neighbour(v(f64::INFINITY, 0.0), 1.0, true)],
            ),
        ];
        for w in &cases {
            for p in &planners {
                let h = p.plan(w, &mut rng(0));
                assert!(h.iter().all(|c| c.is_finite()), "{h} for {w:?}");
                assert!(h.x.abs() <= 0.4 && h.y.abs() <= 0.4 && h.z == 0.0);
            }
        }
        // At the target the agent moves out towards the ring.
        assert!(planners[2].plan(&cases[0], &mut rng(0)).norm() > 1e-3);
    }

    #[test]
    fn dead_band_and_validation() {
        let w = view(v(-1.95, 0.0), vec![neighbour(v(0.0, 3.3), 3.3, true)]);
        assert_eq!(mpc().plan(&w, &mut rng(0)), Vector3::zeros());
        let mut cfg = config();
        cfg.mpc.reference_step = 11;
        let msg = Mpc::new(&cfg).unwrap_err().to_string();
        assert!(msg.contains("mpc.reference_step"), "{msg}");
        let mut cfg = config();
        cfg.mpc.max_speed = 0.0;
        assert!(Mpc::new(&cfg).is_err());
        let p = MpcParams::default();
        let s = serde_json::to_string(&p).unwrap();
        assert!(s.contains("\"model\":\"position_loop\""), "{s}");
        assert_eq!(serde_json::from_str::<MpcParams>(&s).unwrap(), p);
    }

    #[test]
    fn closed_loop_position_loop_model() {
        // Behind the eq. 20 loop it models, the MPC meets the brief's tight bounds: every agent
        // within 0.1 m of the ring and every pair within 0.2 m of d_ij, all in the dead-band
        // (20 seeds: D_T − d_p = −0.002 ± 0.008 m, worst agent 0.057 m, worst pair 0.184 m).
        let cfg = config();
        for seed in 0..5 {
            let out = run(&mpc(), &cfg, &starts(3, seed), 300, PD, seed);
            let s = out.summary();
            let ctx = format!("seed {seed}: {s}");
            assert!(s.worst_target < 0.1, "{ctx}");
            assert!(s.worst_pair < 0.2, "{ctx}");
            assert!(s.min_pair > 0.5, "{ctx}");
            assert!(s.all_in_dead_band, "{ctx}");
        }
    }

    #[test]
    fn closed_loop_acceleration_model_with_perfect_tracking() {
        // The SPEC-literal model where it is exact (the drone reaches p_1 in τ). It overshoots
        // the ring a little (a receding horizon brakes late) and the dead-band then stops the
        // agents slightly inside: over 20 seeds |D_T − d_p| ≤ 0.059 m, |D_I − d_ij| ≤ 0.110 m,
        // worst pair 0.29 m. Asserted: SPEC §7's 0.1 m on D_T, 0.15 m on D_I, the dead-band's
        // per-agent bounds (0.141 m, 0.316 m), no pair closer than 0.5 m, all at rest.
        let cfg = config();
        let dead_band_e = (cfg.cost.lambda_min / cfg.cost.rho).sqrt();
        for seed in 0..5 {
            let out = run(
                &mpc_acceleration(),
                &cfg,
                &starts(3, seed),
                300,
                Tracking::Perfect,
                seed,
            );
            let s = out.summary();
            let ctx = format!("seed {seed}: {s}");
            assert!(s.d_t_err.abs() <= 0.1, "{ctx}");
            assert!(s.d_i_err.abs() <= 0.15, "{ctx}");
            assert!(s.worst_target < dead_band_e, "{ctx}");
            assert!(s.worst_pair < cfg.cost.lambda_min.sqrt(), "{ctx}");
            assert!(s.min_pair > 0.5, "{ctx}");
            assert!(s.all_in_dead_band, "{ctx}");
        }
    }

    #[test]
    fn acceleration_model_crawls_behind_the_position_loop() {
        // Why `position_loop` is the default: behind eq. 20 the acceleration model's first
        // position is a ~2 cm reference and the fleet is still far out after 30 s.
        let cfg = config();
        let s = run(&mpc_acceleration(), &cfg, &starts(3, 0), 300, PD, 0).summary();
        assert!(s.worst_target > 1.0, "{s}");
    }

    #[test]
    #[ignore = "statistics over 20 seeds, run with --ignored --nocapture"]
    fn closed_loop_statistics() {
        let cfg = config();
        for (name, p, tracking) in [
            ("position_loop", mpc(), PD),
            ("acceleration", mpc_acceleration(), Tracking::Perfect),
        ] {
            for seed in 0..20 {
                let s = run(&p, &cfg, &starts(3, seed), 300, tracking, seed).summary();
                println!("{name} {tracking:?} seed {seed}: {s}");
            }
        }
    }

    #[test]
    #[ignore = "timing, run with --ignored --nocapture in release"]
    fn timing() {
        let mut w = view(
            v(4.0, 3.0),
            vec![
                neighbour(v(1.0, 0.8), d_ij3(), true),
                neighbour(v(-2.0, 1.5), d_ij3(), true),
            ],
        );
        w.velocity = v(0.5, 0.3);
        for (name, p) in [
            ("position_loop", mpc()),
            ("acceleration", mpc_acceleration()),
        ] {
            let mut r = rng(1);
            let mut best = f64::INFINITY;
            let mut acc = 0.0;
            for _ in 0..10 {
                let t = std::time::Instant::now();
                for _ in 0..100 {
                    acc += p.plan(std::hint::black_box(&w), &mut r).x;
                }
                best = best.min(t.elapsed().as_secs_f64() * 1e4);
            }
            println!("MPC {name}: {best:.0} µs/plan (N = 10, 3 SCP, 2 neighbours) [{acc:.1}]");
        }
    }
}
