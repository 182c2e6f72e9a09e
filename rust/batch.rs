//! Many fleets stepped together (SPEC §2–§7). One env step of one fleet is the named sequence of
//! stages
//!
//! ```text
//! plan_hold → disturb → integrate (control + RK4 substeps, floor contact) → events → observe
//! (observation, Λ_i, metrics) → reward → autoreset
//! ```
//!
//! Fleets are independent and own their seeded streams, so the batch runs them in parallel on a
//! dedicated rayon pool and the result is bit-identical for any thread count.

use nalgebra::{Vector3, Vector4};
use rand::RngExt;
use rayon::prelude::*;

use crate::control;
use crate::control::PackCtrl;
use crate::dynamics::{self, lanes_of, Pack, PackParams, RigidState, F, LANES};
use crate::error::{Error, Result};
use crate::metrics::{self, Metrics};
use crate::observe::ObsLayout;
use crate::params::{ActionMode, Airframe, Config, DroneParams, Timing};
use crate::planner::{self, cost, LocalView, Neighbour, Planner, PlannerConfig, PlannerKind};
use crate::rng::{self, Rng, Stream};
use crate::scenario::disturbance::{self, Gust};
use crate::scenario::target::TargetState;
use wide::{CmpGt, CmpLe};

/// What happens to a fleet whose episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutoReset {
    /// The next `step` resets it and returns the first observation (Gymnasium's default).
    NextStep,
    /// The same `step` resets it; the final observation is kept in `final_obs` (SB3's contract).
    SameStep,
    /// Never: the caller resets.
    Disabled,
}

impl AutoReset {
    pub const NAMES: [&'static str; 3] = ["next_step", "same_step", "disabled"];

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "next_step" => Ok(Self::NextStep),
            "same_step" => Ok(Self::SameStep),
            "disabled" => Ok(Self::Disabled),
            _ => Err(Error::config(format!(
                "unknown autoreset mode {name:?}; valid modes are: {}",
                Self::NAMES.join(", ")
            ))),
        }
    }
}

/// An agent's life cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Status {
    /// Flying and planning (δ_i = 1).
    Active = 0,
    /// Failed (δ_i = 0) and descending to land (§4.5).
    Failing = 1,
    /// On the floor, motors off.
    Landed = 2,
    /// Hit the floor too fast, tilted past the limit or left the arena.
    Crashed = 3,
}

/// Everything the fleets share: the validated config and what is derived from it.
#[derive(Debug, Clone)]
pub struct Shared {
    pub cfg: Config,
    pub timing: Timing,
    pub layout: ObsLayout,
    pub act_dim: usize,
    pub airframe: Airframe,
    /// d_ij, flat n×n.
    pub desired: Vec<f64>,
    pub planar: bool,
    pub cos_crash: f64,
    pub planner: PlannerConfig,
}

impl Shared {
    pub fn new(cfg: Config) -> Result<Self> {
        cfg.validate()?;
        let timing = cfg.timing()?;
        let layout = ObsLayout { slots: cfg.slots() };
        let planner = PlannerConfig {
            cost: cfg.cost.clone(),
            planar: !cfg.planning_3d,
            plan_dt: cfg.plan_dt,
            pso: Default::default(),
            apf: Default::default(),
            // The MPC plans the references of this very position loop (planner::mpc).
            mpc: crate::planner::mpc::MpcParams {
                loop_kp: cfg.gains.kp(),
                loop_kv: cfg.gains.kv(),
                ..Default::default()
            },
        };
        Ok(Self {
            timing,
            layout,
            act_dim: cfg.action_dim(),
            airframe: Airframe::by_name(&cfg.airframe)?,
            desired: cfg.desired_pairs(),
            planar: !cfg.planning_3d,
            cos_crash: cfg.crash_tilt_deg.to_radians().cos(),
            planner,
            cfg,
        })
    }

    pub fn n(&self) -> usize {
        self.cfg.n_agents
    }
    pub fn obs_dim(&self) -> usize {
        self.layout.dim()
    }
}

/// Number of metrics per fleet in the output: D_T, D_I, d_min, collisions.
pub const N_METRICS: usize = 4;

/// One fleet: its drones as struct-of-arrays, its scenario state and its streams.
#[derive(Debug, Clone)]
pub struct Fleet {
    pub index: u64,
    pub step_count: usize,
    /// Simulated time since the episode started, s.
    pub time: f64,
    pub states: Vec<RigidState>,
    /// Actual motor thrusts, N.
    pub motors: Vec<Vector4<f64>>,
    pub params: Vec<DroneParams>,
    pub status: Vec<Status>,
    /// Held position reference Y_i (eq. 6), m.
    pub reference: Vec<Vector3<f64>>,
    /// Last displacement command h_i, m.
    pub last_h: Vec<Vector3<f64>>,
    /// ‖a_i‖₂ of the last (clipped, normalised) action, for the reward's effort term.
    pub action_norm: Vec<f64>,
    /// `thrust_rates` mode: collective thrust (N) and body rates (rad/s).
    pub rate_cmd: Vec<(f64, Vector3<f64>)>,
    pub gusts: Vec<Gust>,
    pub wind: Vector3<f64>,
    pub target: TargetState,
    /// Λ_i(0) of each live agent (0 for the others).
    pub cost: Vec<f64>,
    pub metrics: Metrics,
    pub collided: Vec<bool>,
    pub obs: Vec<f32>,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// The episode ended on the last step (and, in next-step mode, awaits its reset).
    pub done: bool,
    pub final_obs: Vec<f32>,
    /// The ending step's infos, packed as [`final_info_dim`] (same-step mode).
    pub final_info: Vec<f64>,
    rng_scenario: Rng,
    rng_disturbance: Vec<Rng>,
    pub rng_planner: Vec<Rng>,
    view: LocalView,
    candidates: Vec<(f64, usize)>,
    // Per-step scratch, kept to avoid allocating on the hot path.
    scratch_pos: Vec<Vector3<f64>>,
    scratch_alive: Vec<bool>,
    scratch_radius: Vec<f64>,
    scratch_was_active: Vec<bool>,
    scratch_flying: Vec<usize>,
}

fn sample_start(cfg: &Config, rng: &mut Rng) -> Vec<Vector3<f64>> {
    let n = cfg.n_agents;
    let w = cfg.start_half_width;
    let sep2 = cfg.start_min_separation * cfg.start_min_separation;
    // Rejection sampling; validate() guarantees the square is roomy enough for this to end
    // quickly, and a restart after many failures avoids getting stuck on a bad prefix.
    loop {
        let mut pts: Vec<Vector3<f64>> = Vec::with_capacity(n);
        let mut tries = 0;
        while pts.len() < n && tries < 10_000 {
            tries += 1;
            let x = (rng.random::<f64>() * 2.0 - 1.0) * w;
            let y = (rng.random::<f64>() * 2.0 - 1.0) * w;
            let p = Vector3::new(x, y, cfg.altitude);
            if pts.iter().all(|q| (q - p).xy().norm_squared() >= sep2) {
                pts.push(p);
            }
        }
        if pts.len() == n {
            return pts;
        }
    }
}

impl Fleet {
    pub fn new(sh: &Shared, seed: u64, index: u64) -> Self {
        let n = sh.n();
        let mut f = Self {
            index,
            step_count: 0,
            time: 0.0,
            states: vec![RigidState::at_rest(Vector3::zeros(), 0.0); n],
            motors: vec![Vector4::zeros(); n],
            params: Vec::with_capacity(n),
            status: vec![Status::Active; n],
            reference: vec![Vector3::zeros(); n],
            last_h: vec![Vector3::zeros(); n],
            action_norm: vec![0.0; n],
            rate_cmd: vec![(0.0, Vector3::zeros()); n],
            gusts: vec![Gust::default(); n],
            wind: Vector3::zeros(),
            target: TargetState {
                position: Vector3::zeros(),
                velocity: Vector3::zeros(),
                leg: 0,
            },
            cost: vec![0.0; n],
            metrics: Metrics {
                d_t: f64::NAN,
                d_i: f64::NAN,
                d_min: f64::NAN,
                collisions: 0,
            },
            collided: vec![false; n],
            obs: vec![0.0; n * sh.obs_dim()],
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            done: false,
            final_obs: vec![0.0; n * sh.obs_dim()],
            final_info: vec![0.0; final_info_dim(n)],
            rng_scenario: rng::stream(seed, index, rng::FLEET, Stream::Scenario),
            rng_disturbance: Vec::new(),
            rng_planner: Vec::new(),
            view: LocalView {
                to_target: Vector3::zeros(),
                velocity: Vector3::zeros(),
                target_velocity: Vector3::zeros(),
                target_distance: 0.0,
                last_h: Vector3::zeros(),
                neighbours: Vec::with_capacity(sh.layout.slots),
            },
            candidates: Vec::with_capacity(n),
            scratch_pos: vec![Vector3::zeros(); n],
            scratch_alive: vec![false; n],
            scratch_radius: vec![0.0; n],
            scratch_was_active: Vec::with_capacity(n),
            scratch_flying: Vec::with_capacity(n),
        };
        f.reseed(seed);
        f.reset(sh);
        f
    }

    /// Restart every stream of this fleet from `seed`.
    pub fn reseed(&mut self, seed: u64) {
        let n = self.states.len() as u64;
        self.rng_scenario = rng::stream(seed, self.index, rng::FLEET, Stream::Scenario);
        self.rng_disturbance = (0..n)
            .map(|i| rng::stream(seed, self.index, i, Stream::Disturbance))
            .collect();
        self.rng_planner = (0..n)
            .map(|i| rng::stream(seed, self.index, i, Stream::Planner))
            .collect();
    }

    /// Start a new episode (drawing from the fleet's continuing scenario stream).
    pub fn reset(&mut self, sh: &Shared) {
        let cfg = &sh.cfg;
        let n = sh.n();
        let rng = &mut self.rng_scenario;
        // Domain randomisation: nominal·U[1 − s, 1 + s]; always three draws per drone so the
        // rest of the stream does not shift when a spread is changed.
        let r = &cfg.randomize;
        self.params.clear();
        for _ in 0..n {
            let mut scale = |s: f64| 1.0 + s * (2.0 * rng.random::<f64>() - 1.0);
            let (m, j, t) = (scale(r.mass), scale(r.inertia), scale(r.thrust));
            self.params.push(DroneParams::new(
                &sh.airframe,
                &cfg.gains,
                cfg.motor_tau,
                m,
                j,
                t,
            ));
        }
        let starts = sample_start(cfg, rng);
        for (i, p) in starts.into_iter().enumerate() {
            let yaw = if cfg.random_yaw {
                (rng.random::<f64>() * 2.0 - 1.0) * std::f64::consts::PI
            } else {
                0.0
            };
            self.states[i] = RigidState::at_rest(p, yaw);
            let hover = self.params[i].hover_thrust();
            self.motors[i] = Vector4::repeat(hover / 4.0);
            self.reference[i] = p;
            self.rate_cmd[i] = (hover, Vector3::zeros());
        }
        self.wind = disturbance::episode_wind(&cfg.disturbance, rng);
        self.target = TargetState::reset(&cfg.target, cfg.altitude, rng);
        self.status.iter_mut().for_each(|s| *s = Status::Active);
        self.last_h.iter_mut().for_each(|h| *h = Vector3::zeros());
        self.action_norm.iter_mut().for_each(|a| *a = 0.0);
        self.gusts.iter_mut().for_each(|g| *g = Gust::default());
        self.step_count = 0;
        self.time = 0.0;
        self.done = false;
        self.reward.iter_mut().for_each(|r| *r = 0.0);
        self.terminated.iter_mut().for_each(|t| *t = false);
        self.truncated.iter_mut().for_each(|t| *t = false);
        self.observe(sh);
    }

    /// Stage 1 — plan-hold: turn each live agent's action into the reference it holds for one
    /// planning period (eq. 6), or into thrust/rate commands.
    fn plan_hold(&mut self, sh: &Shared, actions: &[f32]) {
        let cfg = &sh.cfg;
        let a_dim = sh.act_dim;
        for i in 0..sh.n() {
            let a = &actions[i * a_dim..(i + 1) * a_dim];
            let clip = |k: usize| f64::from(a[k]).clamp(-1.0, 1.0);
            let s = &self.states[i];
            self.action_norm[i] = if self.status[i] == Status::Active {
                (0..a_dim).map(|k| clip(k) * clip(k)).sum::<f64>().sqrt()
            } else {
                0.0
            };
            match self.status[i] {
                Status::Active => match cfg.action_mode {
                    ActionMode::Displacement => {
                        let hb = cfg.cost.h_box;
                        let mut h = Vector3::new(clip(0) * hb, clip(1) * hb, 0.0);
                        let mut y = s.p + h;
                        if sh.planar {
                            // 2-D planning: altitude held at the flight altitude (SPEC §3).
                            y.z = cfg.altitude;
                        } else {
                            h.z = clip(2) * hb;
                            y.z = s.p.z + h.z;
                        }
                        self.last_h[i] = h;
                        self.reference[i] = y;
                    }
                    ActionMode::ThrustRates => {
                        let thrust = 0.5 * (clip(0) + 1.0) * self.params[i].thrust_max;
                        let rates = Vector3::new(clip(1), clip(2), clip(3)) * cfg.max_rate;
                        self.rate_cmd[i] = (thrust, rates);
                        self.last_h[i] = Vector3::zeros();
                    }
                },
                Status::Failing => {
                    // Descend in place at the configured speed; the reference goes a little
                    // below the floor so the drone keeps settling until contact.
                    let z =
                        (self.reference[i].z - cfg.failure_descent_speed * cfg.plan_dt).max(-0.3);
                    self.reference[i] = Vector3::new(s.p.x, s.p.y, z.min(s.p.z));
                    self.last_h[i] = Vector3::zeros();
                }
                Status::Landed | Status::Crashed => {}
            }
        }
    }

    /// Stage 2 — disturbances: velocity kicks now, gusts held over the step (SPEC §6).
    fn disturb(&mut self, sh: &Shared) {
        let d = &sh.cfg.disturbance;
        if !d.is_active() {
            return;
        }
        for i in 0..sh.n() {
            let kick = disturbance::step_events(
                d,
                &mut self.gusts[i],
                sh.cfg.plan_dt,
                &mut self.rng_disturbance[i],
            );
            if matches!(self.status[i], Status::Active | Status::Failing) {
                self.states[i].v += kick;
            }
        }
    }

    /// Stage 3 — integrate: controller every `ctrl_every` substeps, motor lag, RK4, floor. The
    /// flying drones go through in packs of [`LANES`], one per SIMD lane.
    fn integrate(&mut self, sh: &Shared) {
        let cfg = &sh.cfg;
        let t = &sh.timing;
        let dt = cfg.sim_dt;
        let (kp, kv) = (F::splat(cfg.gains.kp()), F::splat(cfg.gains.kv()));
        let k_rate = F::splat(cfg.gains.rate_bandwidth);
        let lag = cfg.motor_tau > 0.0;
        let lag_k = F::splat(if lag {
            1.0 - (-dt / cfg.motor_tau).exp()
        } else {
            1.0
        });
        let wind = [
            F::splat(self.wind.x),
            F::splat(self.wind.y),
            F::splat(self.wind.z),
        ];
        let rates_mode = cfg.action_mode == ActionMode::ThrustRates;
        let mut flying = std::mem::take(&mut self.scratch_flying);
        flying.clear();
        flying.extend(
            (0..sh.n()).filter(|&i| matches!(self.status[i], Status::Active | Status::Failing)),
        );
        for group in flying.chunks(LANES) {
            let len = group.len();
            // Missing lanes repeat the first drone; their results are never read.
            let at = |k: usize| group[k.min(len - 1)];
            let states: [RigidState; LANES] = std::array::from_fn(|k| self.states[at(k)]);
            let dps: [&DroneParams; LANES] = std::array::from_fn(|k| &self.params[at(k)]);
            let pp = PackParams::gather(&dps);
            let pc = PackCtrl::gather(&dps);
            let mut pack = Pack::gather(&states);
            let p_d: [F; 3] = std::array::from_fn(|c| lanes_of(group, |&i| self.reference[i][c]));
            let f_ext: [F; 3] = std::array::from_fn(|c| {
                lanes_of(group, |&i| self.gusts[i].accel[c] * self.params[i].mass)
            });
            // Lanes on body-rate commands (active drones in the thrust_rates mode); a failing
            // drone lands under the position controller whatever the mode.
            let rate_lane: [bool; LANES] =
                std::array::from_fn(|k| rates_mode && self.status[at(k)] == Status::Active);
            let any_rates = rate_lane.iter().any(|r| *r);
            let rate_mask = F::new(rate_lane.map(f64::from)).cmp_gt(F::splat(0.5));
            let thrust_cmd = lanes_of(group, |&i| self.rate_cmd[i].0);
            let w_d: [F; 3] = std::array::from_fn(|c| lanes_of(group, |&i| self.rate_cmd[i].1[c]));
            let mut motors: [F; 4] =
                std::array::from_fn(|m| lanes_of(group, |&i| self.motors[i][m]));
            let mut cmd = motors;
            let mut u = control::applied_wrench_pack(&motors, &pc);
            let mut contact: [Option<(RigidState, bool)>; LANES] = [None; LANES];
            let mut ctrl_in = 0;
            for _ in 0..t.substeps {
                // A countdown rather than `k % ctrl_every`: no integer division per substep.
                if ctrl_in == 0 {
                    ctrl_in = t.ctrl_every;
                    let mut w = control::position_control_pack(&pack.x, &p_d, kp, kv, &pc);
                    if any_rates {
                        let tr = control::rate_torque_pack(&pack.x, &w_d, k_rate, &pc);
                        w.thrust = rate_mask.blend(thrust_cmd, w.thrust);
                        for c in 0..3 {
                            w.torque[c] = rate_mask.blend(tr[c], w.torque[c]);
                        }
                    }
                    cmd = control::motor_commands_pack(&w, &pc);
                    if !lag {
                        motors = cmd;
                        u = control::applied_wrench_pack(&motors, &pc);
                    }
                }
                ctrl_in -= 1;
                if lag {
                    motors = control::motor_lag_pack(&motors, &cmd, lag_k);
                    u = control::applied_wrench_pack(&motors, &pc);
                }
                pack = dynamics::rk4_pack(&pack, &u, &f_ext, &wind, &pp, dt);
                if pack.x[2].cmp_le(F::ZERO).any() {
                    // Floor contact: a soft touch is a landing, anything else a crash (SPEC §2).
                    for (k, slot) in contact.iter_mut().enumerate().take(len) {
                        let s = pack.lane(k);
                        if slot.is_none() && s.p.z <= 0.0 {
                            let soft = s.v.norm() <= cfg.landing_speed;
                            *slot = Some((s, soft));
                        }
                    }
                    if contact[..len].iter().all(Option::is_some) {
                        break;
                    }
                }
            }
            for (k, &i) in group.iter().enumerate() {
                match contact[k] {
                    Some((mut s, soft)) => {
                        self.status[i] = if soft {
                            Status::Landed
                        } else {
                            Status::Crashed
                        };
                        s.p.z = 0.0;
                        s.v = Vector3::zeros();
                        s.w = Vector3::zeros();
                        self.states[i] = s;
                        self.motors[i] = Vector4::zeros();
                    }
                    None => {
                        self.states[i] = pack.lane(k);
                        self.motors[i] = Vector4::from_fn(|m, _| motors[m].as_array_ref()[k]);
                    }
                }
            }
        }
        self.scratch_flying = flying;
    }

    /// Stage 4 — events: the clock, scheduled failures, crashes, the moving target.
    fn events(&mut self, sh: &Shared) {
        let cfg = &sh.cfg;
        let t0 = self.time;
        self.step_count += 1;
        self.time = self.step_count as f64 * cfg.plan_dt;
        for f in &cfg.failures {
            // Fires on the step whose interval (t0, t] holds the failure time (t = 0 included).
            let due = (f.time > t0 || (f.time == 0.0 && self.step_count == 1))
                && f.time <= self.time + 1e-9;
            if due && self.status[f.agent] == Status::Active {
                self.status[f.agent] = Status::Failing;
                self.reference[f.agent] = self.states[f.agent].p;
            }
        }
        let w = cfg.arena_half_width;
        for i in 0..sh.n() {
            if !matches!(self.status[i], Status::Active | Status::Failing) {
                continue;
            }
            let s = &mut self.states[i];
            let out = s.p.x.abs() > w || s.p.y.abs() > w || s.p.z > cfg.ceiling;
            if out || dynamics::cos_tilt(&s.q) < sh.cos_crash {
                self.status[i] = Status::Crashed;
                s.v = Vector3::zeros();
                s.w = Vector3::zeros();
                self.motors[i] = Vector4::zeros();
            }
        }
        self.target
            .set_time(&cfg.target, self.time, cfg.plan_dt, &mut self.rng_scenario);
    }

    /// Build agent i's local view (own state relative to the target, the K nearest neighbours
    /// within range l) into the scratch view.
    fn build_view(&mut self, sh: &Shared, i: usize) {
        let n = sh.n();
        let pi = self.states[i].p;
        let vi = self.states[i].v;
        let range = sh.cfg.cost.neighbour_range;
        self.candidates.clear();
        for j in 0..n {
            if j != i {
                let d = metrics::dist(&(self.states[j].p - pi), sh.planar);
                if d <= range {
                    self.candidates.push((d, j));
                }
            }
        }
        // Nearest first; ties broken by index so the order is deterministic.
        self.candidates
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let v = &mut self.view;
        v.to_target = self.target.position - pi;
        v.velocity = vi;
        v.target_velocity = self.target.velocity;
        v.target_distance = sh.cfg.target_distance;
        v.last_h = self.last_h[i];
        v.neighbours.clear();
        for &(_, j) in self.candidates.iter().take(sh.layout.slots) {
            v.neighbours.push(Neighbour {
                rel_pos: self.states[j].p - pi,
                rel_vel: self.states[j].v - vi,
                desired: sh.desired[i * n + j],
                alive: self.status[j] == Status::Active,
            });
        }
    }

    /// Stage 5 — observe: observation rows, Λ_i(0), metrics.
    fn observe(&mut self, sh: &Shared) {
        let o_dim = sh.obs_dim();
        for i in 0..sh.n() {
            self.build_view(sh, i);
            let row = &mut self.obs[i * o_dim..(i + 1) * o_dim];
            write_row(&self.view, &self.states[i], &sh.layout, row);
            self.cost[i] = if self.status[i] == Status::Active {
                cost::local_cost(&self.view, &Vector3::zeros(), &sh.cfg.cost, sh.planar)
            } else {
                0.0
            };
        }
        for i in 0..sh.n() {
            self.scratch_pos[i] = self.states[i].p;
            self.scratch_alive[i] = self.status[i] == Status::Active;
            self.scratch_radius[i] = self.params[i].body_radius;
        }
        self.metrics = metrics::compute(
            &self.scratch_pos,
            &self.scratch_alive,
            &self.scratch_radius,
            &self.target.position,
            sh.planar,
            &mut self.collided,
        );
    }

    /// Stage 6 — reward: −scale·Λ_i(0) − effort and speed terms − penalties for live agents;
    /// a crash costs once.
    fn reward(&mut self, sh: &Shared, was_active: &[bool]) {
        let cfg = &sh.cfg;
        for i in 0..sh.n() {
            let mut r = 0.0;
            match self.status[i] {
                Status::Active => {
                    r -= cfg.reward_scale * self.cost[i];
                    // Off by default (the paper's cost only); a small effort/speed cost makes
                    // a learned policy settle on the ring instead of drifting along it.
                    r -= cfg.action_penalty * self.action_norm[i];
                    r -= cfg.speed_penalty * self.states[i].v.norm();
                    if self.collided[i] {
                        r -= cfg.collision_penalty;
                    }
                }
                Status::Crashed if was_active[i] => r -= cfg.crash_penalty,
                _ => {}
            }
            self.reward[i] = r as f32;
            self.terminated[i] = self.status[i] != Status::Active;
        }
    }

    /// One env step of this fleet (actions already validated), with autoreset.
    pub fn step(&mut self, sh: &Shared, actions: &[f32], mode: AutoReset) {
        if self.done && mode == AutoReset::NextStep {
            self.reset(sh);
            return;
        }
        let mut was_active = std::mem::take(&mut self.scratch_was_active);
        was_active.clear();
        was_active.extend(self.status.iter().map(|s| *s == Status::Active));
        self.plan_hold(sh, actions);
        self.disturb(sh);
        self.integrate(sh);
        self.events(sh);
        self.observe(sh);
        self.reward(sh, &was_active);
        self.scratch_was_active = was_active;
        let time_up = self.step_count >= sh.timing.max_steps;
        for i in 0..sh.n() {
            self.truncated[i] = time_up && !self.terminated[i];
        }
        self.done = time_up || self.terminated.iter().all(|t| *t);
        if self.done && mode == AutoReset::SameStep {
            self.final_obs.copy_from_slice(&self.obs);
            self.pack_final_info();
            let (reward, term, trunc) = (
                self.reward.clone(),
                self.terminated.clone(),
                self.truncated.clone(),
            );
            self.reset(sh);
            // The step's own results stand; only the observation is the new episode's.
            self.reward = reward;
            self.terminated = term;
            self.truncated = trunc;
            self.done = true;
        }
    }

    /// The planner's actions for every agent of this fleet, from their observations.
    pub fn expert_actions(&mut self, sh: &Shared, p: &dyn Planner, out: &mut [f32]) {
        let o_dim = sh.obs_dim();
        let a_dim = sh.act_dim;
        for i in 0..sh.n() {
            let a = &mut out[i * a_dim..(i + 1) * a_dim];
            if self.status[i] != Status::Active {
                a.iter_mut().for_each(|x| *x = 0.0);
                continue;
            }
            let view = LocalView::from_obs(&self.obs[i * o_dim..(i + 1) * o_dim], &sh.layout);
            let h = p.plan(&view, &mut self.rng_planner[i]);
            planner::action_of(&h, sh.cfg.cost.h_box, a);
        }
    }
}

/// Length of one fleet's packed final info: per agent position (3), Λ_i (1), status (1); then
/// D_T, D_I, d_min, collisions and the episode time.
pub fn final_info_dim(n: usize) -> usize {
    5 * n + N_METRICS + 1
}

impl Fleet {
    /// Keep the ending step's infos before a same-step reset overwrites them.
    fn pack_final_info(&mut self) {
        let n = self.states.len();
        let f = &mut self.final_info;
        for i in 0..n {
            f[3 * i..3 * i + 3].copy_from_slice(self.states[i].p.as_slice());
            f[3 * n + i] = self.cost[i];
            f[4 * n + i] = f64::from(self.status[i] as u8);
        }
        let m = &self.metrics;
        f[5 * n..5 * n + N_METRICS].copy_from_slice(&[
            m.d_t,
            m.d_i,
            m.d_min,
            f64::from(m.collisions),
        ]);
        f[5 * n + N_METRICS] = self.time;
    }
}

/// Write one observation row from a view and the agent's own rigid state.
fn write_row(v: &LocalView, s: &RigidState, layout: &ObsLayout, row: &mut [f32]) {
    let put3 = |row: &mut [f32], o: usize, x: &Vector3<f64>| {
        row[o] = x.x as f32;
        row[o + 1] = x.y as f32;
        row[o + 2] = x.z as f32;
    };
    put3(row, ObsLayout::TARGET_OFFSET, &v.to_target);
    put3(row, ObsLayout::VELOCITY, &v.velocity);
    let q = &s.q;
    row[ObsLayout::ATTITUDE] = q.w as f32;
    row[ObsLayout::ATTITUDE + 1] = q.i as f32;
    row[ObsLayout::ATTITUDE + 2] = q.j as f32;
    row[ObsLayout::ATTITUDE + 3] = q.k as f32;
    put3(row, ObsLayout::ANGULAR_VELOCITY, &s.w);
    put3(row, ObsLayout::TARGET_VELOCITY, &v.target_velocity);
    row[ObsLayout::TARGET_DISTANCE] = v.target_distance as f32;
    put3(row, ObsLayout::LAST_H, &v.last_h);
    for k in 0..layout.slots {
        let o = layout.slot_offset(k);
        let slot = &mut row[o..o + ObsLayout::SLOT];
        match v.neighbours.get(k) {
            Some(nb) => {
                put3(slot, ObsLayout::SLOT_REL_POS, &nb.rel_pos);
                put3(slot, ObsLayout::SLOT_REL_VEL, &nb.rel_vel);
                slot[ObsLayout::SLOT_DESIRED] = nb.desired as f32;
                slot[ObsLayout::SLOT_ALIVE] = f32::from(u8::from(nb.alive));
                slot[ObsLayout::SLOT_VALID] = 1.0;
            }
            None => slot.iter_mut().for_each(|x| *x = 0.0),
        }
    }
}

/// The caller's output buffers (numpy arrays on the Python side), flat and C-ordered.
pub struct Outputs<'a> {
    /// [E, n, O]
    pub obs: &'a mut [f32],
    /// [E, n]
    pub reward: &'a mut [f32],
    pub terminated: &'a mut [bool],
    pub truncated: &'a mut [bool],
    /// [E, n, 3], world, m
    pub position: &'a mut [f64],
    /// [E, n, 3], world, m/s
    pub velocity: &'a mut [f64],
    /// [E, 3]
    pub target: &'a mut [f64],
    /// [E, n]: Λ_i(0)
    pub cost: &'a mut [f64],
    /// [E, n]
    pub alive: &'a mut [bool],
    /// [E, n]: `Status` as u8
    pub status: &'a mut [u8],
    /// [E, N_METRICS]
    pub metrics: &'a mut [f64],
    /// [E]: episode time, s
    pub time: &'a mut [f64],
    /// [E]: the fleet's episode ended on this step
    pub done: &'a mut [bool],
    /// [E, n, O]: the last observation of an episode that ended this step (same-step mode)
    pub final_obs: &'a mut [f32],
    /// [E, final_info_dim(n)]: the ending step's infos (same-step mode)
    pub final_info: &'a mut [f64],
}

/// One fleet's share of [`Outputs`].
struct FleetOut<'a> {
    obs: &'a mut [f32],
    reward: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
    position: &'a mut [f64],
    velocity: &'a mut [f64],
    target: &'a mut [f64],
    cost: &'a mut [f64],
    alive: &'a mut [bool],
    status: &'a mut [u8],
    metrics: &'a mut [f64],
    time: &'a mut f64,
    done: &'a mut bool,
    final_obs: &'a mut [f32],
    final_info: &'a mut [f64],
}

impl Outputs<'_> {
    fn check(&self, e: usize, sh: &Shared) -> Result<()> {
        let n = sh.n();
        let o = sh.obs_dim();
        let checks: [(&str, usize, usize); 15] = [
            ("obs", self.obs.len(), e * n * o),
            ("reward", self.reward.len(), e * n),
            ("terminated", self.terminated.len(), e * n),
            ("truncated", self.truncated.len(), e * n),
            ("position", self.position.len(), e * n * 3),
            ("velocity", self.velocity.len(), e * n * 3),
            ("target", self.target.len(), e * 3),
            ("cost", self.cost.len(), e * n),
            ("alive", self.alive.len(), e * n),
            ("status", self.status.len(), e * n),
            ("metrics", self.metrics.len(), e * N_METRICS),
            ("time", self.time.len(), e),
            ("done", self.done.len(), e),
            ("final_obs", self.final_obs.len(), e * n * o),
            ("final_info", self.final_info.len(), e * final_info_dim(n)),
        ];
        for (what, got, want) in checks {
            if got != want {
                return Err(Error::Shape {
                    what: format!("output buffer {what}"),
                    expected: format!("{want} elements"),
                    got: format!("{got} elements"),
                });
            }
        }
        Ok(())
    }

    fn split(&mut self, e: usize, sh: &Shared) -> Vec<FleetOut<'_>> {
        let n = sh.n();
        let o = sh.obs_dim();
        let mut obs = self.obs.chunks_mut(n * o);
        let mut reward = self.reward.chunks_mut(n);
        let mut terminated = self.terminated.chunks_mut(n);
        let mut truncated = self.truncated.chunks_mut(n);
        let mut position = self.position.chunks_mut(n * 3);
        let mut velocity = self.velocity.chunks_mut(n * 3);
        let mut target = self.target.chunks_mut(3);
        let mut cost = self.cost.chunks_mut(n);
        let mut alive = self.alive.chunks_mut(n);
        let mut status = self.status.chunks_mut(n);
        let mut metrics = self.metrics.chunks_mut(N_METRICS);
        let mut time = self.time.iter_mut();
        let mut done = self.done.iter_mut();
        let mut final_obs = self.final_obs.chunks_mut(n * o);
        let mut final_info = self.final_info.chunks_mut(final_info_dim(n));
        // Lengths were checked by `check`, so every iterator yields exactly `e` items.
        (0..e)
            .filter_map(|_| {
                Some(FleetOut {
                    obs: obs.next()?,
                    reward: reward.next()?,
                    terminated: terminated.next()?,
                    truncated: truncated.next()?,
                    position: position.next()?,
                    velocity: velocity.next()?,
                    target: target.next()?,
                    cost: cost.next()?,
                    alive: alive.next()?,
                    status: status.next()?,
                    metrics: metrics.next()?,
                    time: time.next()?,
                    done: done.next()?,
                    final_obs: final_obs.next()?,
                    final_info: final_info.next()?,
                })
            })
            .collect()
    }
}

impl Fleet {
    fn emit(&self, out: &mut FleetOut<'_>, with_final: bool) {
        out.obs.copy_from_slice(&self.obs);
        out.reward.copy_from_slice(&self.reward);
        out.terminated.copy_from_slice(&self.terminated);
        out.truncated.copy_from_slice(&self.truncated);
        for (i, s) in self.states.iter().enumerate() {
            out.position[3 * i..3 * i + 3].copy_from_slice(s.p.as_slice());
            out.velocity[3 * i..3 * i + 3].copy_from_slice(s.v.as_slice());
            out.alive[i] = self.status[i] == Status::Active;
            out.status[i] = self.status[i] as u8;
        }
        out.target.copy_from_slice(self.target.position.as_slice());
        out.cost.copy_from_slice(&self.cost);
        let m = &self.metrics;
        out.metrics
            .copy_from_slice(&[m.d_t, m.d_i, m.d_min, f64::from(m.collisions)]);
        *out.time = self.time;
        *out.done = self.done;
        if with_final {
            out.final_obs.copy_from_slice(&self.final_obs);
            out.final_info.copy_from_slice(&self.final_info);
        }
    }
}

/// Below this many fleets a step runs on the calling thread: a rayon `install` costs more than
/// it saves for a handful of fleets (TOOLCHAIN.md).
const MIN_PARALLEL_FLEETS: usize = 4;

/// E fleets × n agents.
pub struct Batch {
    pub shared: Shared,
    pub fleets: Vec<Fleet>,
    pub autoreset: AutoReset,
    pool: Option<rayon::ThreadPool>,
    planners: [Option<Box<dyn Planner>>; 3],
    pub seed: u64,
}

impl Batch {
    pub fn new(
        cfg: Config,
        num_fleets: usize,
        seed: u64,
        num_threads: Option<usize>,
        autoreset: AutoReset,
    ) -> Result<Self> {
        if num_fleets == 0 || num_fleets > 1 << 20 {
            return Err(Error::config(format!(
                "num_fleets = {num_fleets} must be in [1, 1048576]"
            )));
        }
        let threads = match num_threads {
            Some(0) => return Err(Error::config("num_threads = 0 must be >= 1 (or None)")),
            Some(t) if t > 256 => {
                return Err(Error::config(format!("num_threads = {t} must be <= 256")))
            }
            Some(t) => t,
            None => std::thread::available_parallelism().map_or(1, |n| n.get()),
        };
        let shared = Shared::new(cfg)?;
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("uav_env-{i}"))
                    .build()
                    .map_err(|e| Error::config(format!("cannot start {threads} threads: {e}")))?,
            )
        } else {
            None
        };
        let fleets = (0..num_fleets as u64)
            .map(|e| Fleet::new(&shared, seed, e))
            .collect();
        Ok(Self {
            shared,
            fleets,
            autoreset,
            pool,
            planners: [None, None, None],
            seed,
        })
    }

    pub fn num_fleets(&self) -> usize {
        self.fleets.len()
    }

    pub fn num_threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or(1, rayon::ThreadPool::current_num_threads)
    }

    /// Run `f` on every fleet with its output share, in parallel when it pays.
    fn for_each<F>(&mut self, out: &mut Outputs<'_>, f: F)
    where
        F: Fn(&Shared, &mut Fleet, &mut FleetOut<'_>) + Sync,
    {
        let e = self.fleets.len();
        let mut outs = out.split(e, &self.shared);
        let sh = &self.shared;
        let fleets = &mut self.fleets;
        match &self.pool {
            Some(pool) if e >= MIN_PARALLEL_FLEETS => pool.install(|| {
                fleets
                    .par_iter_mut()
                    .zip(outs.par_iter_mut())
                    .with_min_len(2)
                    .for_each(|(fl, o)| f(sh, fl, o));
            }),
            _ => {
                for (fl, o) in fleets.iter_mut().zip(outs.iter_mut()) {
                    f(sh, fl, o);
                }
            }
        }
    }

    /// Reseed every stream from `seed` and start new episodes everywhere.
    pub fn reset(&mut self, seed: u64, out: &mut Outputs<'_>) -> Result<()> {
        out.check(self.fleets.len(), &self.shared)?;
        self.seed = seed;
        self.for_each(out, |sh, fl, o| {
            fl.reseed(seed);
            fl.reset(sh);
            fl.emit(o, false);
        });
        Ok(())
    }

    /// Start new episodes in the fleets where `mask` is true (their streams continue); the
    /// others are left as they are. All outputs are rewritten from the fleets' current state.
    pub fn reset_mask(&mut self, mask: &[bool], out: &mut Outputs<'_>) -> Result<()> {
        let e = self.fleets.len();
        if mask.len() != e {
            return Err(Error::Shape {
                what: "reset_mask".into(),
                expected: format!("({e},) booleans"),
                got: format!("({},)", mask.len()),
            });
        }
        out.check(e, &self.shared)?;
        for (fl, &m) in self.fleets.iter_mut().zip(mask) {
            if m {
                fl.reset(&self.shared);
            }
        }
        self.for_each(out, |_, fl, o| fl.emit(o, false));
        Ok(())
    }

    /// Validate a batch of actions [E, n, A] without touching any state.
    pub fn check_actions(&self, actions: &[f32]) -> Result<()> {
        let (e, n, a) = (self.fleets.len(), self.shared.n(), self.shared.act_dim);
        if actions.len() != e * n * a {
            return Err(Error::Shape {
                what: "actions".into(),
                expected: format!("({e}, {n}, {a})"),
                got: format!("{} elements", actions.len()),
            });
        }
        if let Some(index) = actions.iter().position(|x| !x.is_finite()) {
            return Err(Error::NonFinite {
                what: "actions".into(),
                index,
            });
        }
        Ok(())
    }

    /// One env step of every fleet.
    pub fn step(&mut self, actions: &[f32], out: &mut Outputs<'_>) -> Result<()> {
        self.check_actions(actions)?;
        out.check(self.fleets.len(), &self.shared)?;
        let mode = self.autoreset;
        let per = self.shared.n() * self.shared.act_dim;
        let same = mode == AutoReset::SameStep;
        self.for_each(out, |sh, fl, o| {
            let e = fl.index as usize;
            fl.step(sh, &actions[e * per..(e + 1) * per], mode);
            fl.emit(o, same && fl.done);
        });
        Ok(())
    }

    /// The named expert's actions [E, n, A] for the current observations, drawn from each
    /// agent's planner stream.
    pub fn expert_actions(&mut self, kind: PlannerKind, out: &mut [f32]) -> Result<()> {
        let (e, n, a) = (self.fleets.len(), self.shared.n(), self.shared.act_dim);
        if self.shared.cfg.action_mode != ActionMode::Displacement {
            return Err(Error::State(
                "experts output displacement actions; this env uses action_mode='thrust_rates'"
                    .into(),
            ));
        }
        if out.len() != e * n * a {
            return Err(Error::Shape {
                what: "expert action buffer".into(),
                expected: format!("({e}, {n}, {a})"),
                got: format!("{} elements", out.len()),
            });
        }
        let slot = kind as usize;
        if self.planners[slot].is_none() {
            self.planners[slot] = Some(planner::build(kind, &self.shared.planner)?);
        }
        let p: &dyn Planner = self.planners[slot].as_deref().expect("built above");
        let sh = &self.shared;
        let per = n * a;
        let run = |(fl, o): (&mut Fleet, &mut [f32])| fl.expert_actions(sh, p, o);
        match &self.pool {
            Some(pool) if e >= MIN_PARALLEL_FLEETS => pool.install(|| {
                self.fleets
                    .par_iter_mut()
                    .zip(out.par_chunks_mut(per))
                    .for_each(run);
            }),
            _ => self
                .fleets
                .iter_mut()
                .zip(out.chunks_mut(per))
                .for_each(run),
        }
        Ok(())
    }

    /// Replace the planner parameters used by `expert_actions` (validated on next use).
    pub fn set_planner_config(&mut self, cfg: PlannerConfig) {
        self.shared.planner = cfg;
        self.planners = [None, None, None];
    }

    /// Size of one fleet's global state row (see [`Batch::global_state`]).
    pub fn state_dim(&self) -> usize {
        self.shared.n() * 14 + 6
    }

    /// The centralised state of each fleet [E, n·14 + 6]: per agent p, v, q (w, x, y, z), ω,
    /// alive; then the target's position and velocity.
    pub fn global_state(&self, out: &mut [f32]) -> Result<()> {
        let d = self.state_dim();
        if out.len() != self.fleets.len() * d {
            return Err(Error::Shape {
                what: "state buffer".into(),
                expected: format!("({}, {d})", self.fleets.len()),
                got: format!("{} elements", out.len()),
            });
        }
        for (fl, row) in self.fleets.iter().zip(out.chunks_mut(d)) {
            let mut k = 0;
            let mut put = |x: f64| {
                row[k] = x as f32;
                k += 1;
            };
            for (s, st) in fl.states.iter().zip(&fl.status) {
                s.p.iter().chain(s.v.iter()).for_each(|x| put(*x));
                [s.q.w, s.q.i, s.q.j, s.q.k].iter().for_each(|x| put(*x));
                s.w.iter().for_each(|x| put(*x));
                put(f64::from(u8::from(*st == Status::Active)));
            }
            fl.target
                .position
                .iter()
                .chain(fl.target.velocity.iter())
                .for_each(|x| put(*x));
        }
        Ok(())
    }
}

/// Owned output buffers, for Rust callers and tests.
#[derive(Debug, Clone)]
pub struct OwnedOutputs {
    pub obs: Vec<f32>,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub target: Vec<f64>,
    pub cost: Vec<f64>,
    pub alive: Vec<bool>,
    pub status: Vec<u8>,
    pub metrics: Vec<f64>,
    pub time: Vec<f64>,
    pub done: Vec<bool>,
    pub final_obs: Vec<f32>,
    pub final_info: Vec<f64>,
}

impl OwnedOutputs {
    pub fn new(b: &Batch) -> Self {
        let (e, n, o) = (b.num_fleets(), b.shared.n(), b.shared.obs_dim());
        Self {
            obs: vec![0.0; e * n * o],
            reward: vec![0.0; e * n],
            terminated: vec![false; e * n],
            truncated: vec![false; e * n],
            position: vec![0.0; e * n * 3],
            velocity: vec![0.0; e * n * 3],
            target: vec![0.0; e * 3],
            cost: vec![0.0; e * n],
            alive: vec![false; e * n],
            status: vec![0; e * n],
            metrics: vec![0.0; e * N_METRICS],
            time: vec![0.0; e],
            done: vec![false; e],
            final_obs: vec![0.0; e * n * o],
            final_info: vec![0.0; e * final_info_dim(n)],
        }
    }

    pub fn view(&mut self) -> Outputs<'_> {
        Outputs {
            obs: &mut self.obs,
            reward: &mut self.reward,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
            position: &mut self.position,
            velocity: &mut self.velocity,
            target: &mut self.target,
            cost: &mut self.cost,
            alive: &mut self.alive,
            status: &mut self.status,
            metrics: &mut self.metrics,
            time: &mut self.time,
            done: &mut self.done,
            final_obs: &mut self.final_obs,
            final_info: &mut self.final_info,
        }
    }
}
