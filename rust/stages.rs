//! One env step of one fleet as a named sequence of free stage functions (SPEC §2–§7):
//!
//! ```text
//! act → disturb → integrate (control + RK4 substeps, floor contact) → events → broadcast
//!     → observe → metrics → reward → terminate
//! ```
//!
//! Each stage takes what it reads and writes only what it owns, so each is tested alone
//! (below). `reset_episode` starts an episode. The batch (`batch.rs`) strings them together.

use nalgebra::{Vector3, Vector4};
use rand::RngExt;

use crate::control::{self, PackCtrl, CTRL_VALUES};
use crate::dynamics::{self, Pack, PackParams, PackPoint, RigidState, DYN_VALUES};
use crate::error::Result;
use crate::metrics::{self, Metrics};
use crate::neighbours::{Grid, GRID_MIN, SCAN};
use crate::observe::ObsLayout;
use crate::params::{ActionMode, Airframe, Config, DroneParams, Timing};
use crate::planner::{cost, LocalView, Neighbour, PlannerConfig};
use crate::rng::{self, Rng};
use crate::scenario::disturbance::{self, Gust};
use crate::scenario::target::TargetState;
use crate::simd::{array, Lanes, MAX_LANES};
use crate::state::{Broadcast, Clock, Commands, Drones, FleetState, Status, World};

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
    /// d_{i,i+1 mod n} of the ring-neighbour pairs, for E_F (one pair for n = 2, none below).
    pub ring: Vec<f64>,
    pub planar: bool,
    pub cos_crash: f64,
    /// Derived from `cfg` (its `cost`, `pso`, `apf`, `mpc`, `gains`): never set on its own.
    pub planner: PlannerConfig,
}

fn ring_pairs(cfg: &Config) -> Vec<f64> {
    let n = cfg.n_agents;
    let d = cfg.desired_pairs();
    let pairs = match n {
        0 | 1 => 0,
        2 => 1,
        _ => n,
    };
    (0..pairs).map(|i| d[i * n + (i + 1) % n]).collect()
}

impl Shared {
    pub fn new(cfg: Config) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            timing: cfg.timing()?,
            layout: ObsLayout { slots: cfg.slots() },
            act_dim: cfg.action_dim(),
            airframe: Airframe::by_name(&cfg.sim.airframe)?,
            desired: cfg.desired_pairs(),
            ring: ring_pairs(&cfg),
            planar: cfg.planar(),
            cos_crash: cfg.termination.crash_tilt_deg.to_radians().cos(),
            planner: cfg.planner_config(),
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

/// Per-step scratch, kept to avoid allocating on the hot path. Never part of the state.
#[derive(Debug, Clone)]
pub struct Scratch {
    view: LocalView,
    candidates: Vec<(f64, usize)>,
    grid: Grid,
    /// Per agent, how far its first neighbour search reaches (a hint, never a result).
    reach: Vec<f64>,
    /// The K nearest so far of the agent being observed (see [`nearest_heard`]).
    best: [u128; SORTED_SLOTS_MAX],
    /// What the agents hear this step: the broadcast of `comm.latency` periods ago.
    heard_p: Vec<Vector3<f64>>,
    heard_v: Vec<Vector3<f64>>,
    heard_active: Vec<bool>,
    pos: Vec<Vector3<f64>>,
    alive: Vec<bool>,
    body: Vec<bool>,
    radius: Vec<f64>,
    pub was_active: Vec<bool>,
}

impl Scratch {
    pub fn new(n: usize, slots: usize) -> Self {
        Self {
            view: LocalView {
                to_target: Vector3::zeros(),
                velocity: Vector3::zeros(),
                target_velocity: Vector3::zeros(),
                target_distance: 0.0,
                last_h: Vector3::zeros(),
                neighbours: Vec::with_capacity(slots),
            },
            candidates: Vec::with_capacity(n),
            grid: Grid::default(),
            reach: vec![f64::INFINITY; n],
            best: [0; SORTED_SLOTS_MAX],
            heard_p: vec![Vector3::zeros(); n],
            heard_v: vec![Vector3::zeros(); n],
            heard_active: vec![false; n],
            pos: vec![Vector3::zeros(); n],
            alive: vec![false; n],
            body: vec![false; n],
            radius: vec![0.0; n],
            was_active: Vec::with_capacity(n),
        }
    }
}

fn sample_start(cfg: &Config, rng: &mut Rng) -> Vec<Vector3<f64>> {
    let n = cfg.n_agents;
    let w = cfg.start.half_width;
    let sep2 = cfg.start.min_separation * cfg.start.min_separation;
    // Rejection sampling; validate() guarantees the square is roomy enough for this to end
    // quickly, and a restart after many failures avoids getting stuck on a bad prefix. The
    // budget grows with n: every drone needs its own tries.
    let budget = 10_000 + 200 * n;
    loop {
        let mut pts: Vec<Vector3<f64>> = Vec::with_capacity(n);
        let mut tries = 0;
        while pts.len() < n && tries < budget {
            tries += 1;
            let x = (rng.random::<f64>() * 2.0 - 1.0) * w;
            let y = (rng.random::<f64>() * 2.0 - 1.0) * w;
            let p = Vector3::new(x, y, cfg.sim.altitude);
            if pts.iter().all(|q| (q - p).xy().norm_squared() >= sep2) {
                pts.push(p);
            }
        }
        if pts.len() == n {
            return pts;
        }
    }
}

/// Start a new episode: draw parameters, starts, wind and target from the fleet's continuing
/// scenario stream; everything else back to its initial value. Writes the drones' parameters.
pub fn reset_episode(sh: &Shared, st: &mut FleetState, params: &mut Vec<DroneParams>) {
    let cfg = &sh.cfg;
    let n = sh.n();
    let rng = &mut st.rng.scenario;
    // Domain randomisation: nominal·U[1 − s, 1 + s]; always three draws per drone so the rest
    // of the stream does not shift when a spread is changed.
    let r = &cfg.randomize;
    for k in 0..n {
        let mut scale = |s: f64| 1.0 + s * (2.0 * rng.random::<f64>() - 1.0);
        st.drones.scales[k] = [scale(r.mass), scale(r.inertia), scale(r.thrust)];
    }
    st.drones.params_into(cfg, &sh.airframe, params);
    let starts = sample_start(cfg, rng);
    for (i, p) in starts.into_iter().enumerate() {
        let yaw = if cfg.start.random_yaw {
            (rng.random::<f64>() * 2.0 - 1.0) * std::f64::consts::PI
        } else {
            0.0
        };
        st.drones.rigid[i] = RigidState::at_rest(p, yaw);
        let hover = params[i].hover_thrust();
        st.drones.motors[i] = Vector4::repeat(hover / 4.0);
        st.cmd.reference[i] = p;
        st.cmd.rate_cmd[i] = (hover, Vector3::zeros());
    }
    st.world.wind = disturbance::episode_wind(&cfg.disturbance, rng);
    st.world.target = TargetState::reset(&cfg.target, cfg.sim.altitude, rng);
    if sh.n() > 3 {
        // SPEC §10: index chords need drones in ring order, so the starts are numbered by
        // their angle around the target (for n ≤ 3 every chord is equal and the draw order
        // stands). Sorting consumes no draw.
        let c = st.world.target.position;
        let angle = |p: &Vector3<f64>| (p.y - c.y).atan2(p.x - c.x);
        let mut order: Vec<usize> = (0..n).collect();
        let rigid = &st.drones.rigid;
        order.sort_by(|&a, &b| angle(&rigid[a].p).total_cmp(&angle(&rigid[b].p)));
        let sorted: Vec<RigidState> = order.iter().map(|&k| rigid[k]).collect();
        for (i, r) in sorted.into_iter().enumerate() {
            st.drones.rigid[i] = r;
            st.cmd.reference[i] = r.p;
        }
    }
    st.world.gusts.iter_mut().for_each(|g| *g = Gust::default());
    st.drones
        .status
        .iter_mut()
        .for_each(|s| *s = Status::Active);
    st.cmd.last_h.iter_mut().for_each(|h| *h = Vector3::zeros());
    st.cmd.action_norm.iter_mut().for_each(|a| *a = 0.0);
    st.clock = Clock {
        step_count: 0,
        time: 0.0,
        done: false,
    };
    st.heard.clear();
    if cfg.comm.latency > 0 {
        let now = Broadcast::of(&st.drones);
        st.heard
            .extend(std::iter::repeat_n(now, cfg.comm.latency + 1));
    }
}

/// Stage 5 — broadcast: with latency k, each agent's position, velocity and δ join the
/// message history, which keeps the last k + 1 (agents hear the oldest). Reuses the oldest
/// buffer, so the step does not allocate.
pub fn broadcast(drones: &Drones, heard: &mut std::collections::VecDeque<Broadcast>) {
    let Some(mut b) = heard.pop_front() else {
        return;
    };
    for (i, r) in drones.rigid.iter().enumerate() {
        b.p[i] = r.p;
        b.v[i] = r.v;
        b.active[i] = drones.status[i] == Status::Active;
    }
    heard.push_back(b);
}

/// The displacement of a 3-D action (a_x, a_y, a_z), each in [−1, 1] [SPEC §4 choice]:
/// (a_x·h_box, a_y·h_box, a_z·h_max), scaled down to ‖h‖ = h_max if it is longer (no h_min rule:
/// a policy may stand still). Every h a planner bounds is an action (`planner::action_of`) that
/// maps back to it.
pub fn displacement_3d(cfg: &Config, ax: f64, ay: f64, az: f64) -> Vector3<f64> {
    let c = &cfg.cost;
    let h = Vector3::new(ax * c.h_box, ay * c.h_box, az * c.h_max);
    let n = h.norm();
    if n > c.h_max {
        h * (c.h_max / n)
    } else {
        h
    }
}

/// Stage 1 — act: turn each live agent's action into the reference it holds for one planning
/// period (eq. 6), or into thrust/rate commands; a failing member's reference descends.
pub fn act(
    sh: &Shared,
    actions: &[f32],
    drones: &Drones,
    params: &[DroneParams],
    cmd: &mut Commands,
) {
    let cfg = &sh.cfg;
    let a_dim = sh.act_dim;
    for i in 0..sh.n() {
        let a = &actions[i * a_dim..(i + 1) * a_dim];
        let clip = |k: usize| f64::from(a[k]).clamp(-1.0, 1.0);
        let s = &drones.rigid[i];
        let status = drones.status[i];
        cmd.action_norm[i] = if status == Status::Active {
            (0..a_dim).map(|k| clip(k) * clip(k)).sum::<f64>().sqrt()
        } else {
            0.0
        };
        match status {
            Status::Active => match cfg.sim.action_mode {
                ActionMode::Displacement => {
                    let hb = cfg.cost.h_box;
                    let mut h = Vector3::new(clip(0) * hb, clip(1) * hb, 0.0);
                    let y = if sh.planar {
                        // 2-D planning: altitude held at the flight altitude (SPEC §3).
                        let mut y = s.p + h;
                        y.z = cfg.sim.altitude;
                        y
                    } else {
                        h = displacement_3d(cfg, clip(0), clip(1), clip(2));
                        let mut y = s.p + h;
                        // The floor clearance [SPEC §4 choice], for any policy.
                        if y.z < cfg.sim.min_altitude {
                            y.z = cfg.sim.min_altitude;
                            h.z = y.z - s.p.z;
                        }
                        y
                    };
                    cmd.last_h[i] = h;
                    cmd.reference[i] = y;
                }
                ActionMode::ThrustRates => {
                    let thrust = 0.5 * (clip(0) + 1.0) * params[i].thrust_max;
                    let rates = Vector3::new(clip(1), clip(2), clip(3)) * cfg.sim.max_rate;
                    cmd.rate_cmd[i] = (thrust, rates);
                    cmd.last_h[i] = Vector3::zeros();
                }
            },
            Status::Failing => {
                // Descend in place at the configured speed; the reference goes a little below
                // the floor so the drone keeps settling until contact.
                let z = (cmd.reference[i].z
                    - cfg.termination.failure_descent_speed * cfg.sim.plan_dt)
                    .max(-0.3);
                cmd.reference[i] = Vector3::new(s.p.x, s.p.y, z.min(s.p.z));
                cmd.last_h[i] = Vector3::zeros();
            }
            Status::Landed | Status::Crashed => {}
        }
    }
}

/// Stage 2 — disturb: velocity kicks now, gusts held over the step (SPEC §6). Every drone's
/// stream advances whatever its status, so streams stay aligned with the step count.
pub fn disturb(
    sh: &Shared,
    status: &[Status],
    rigid: &mut [RigidState],
    gusts: &mut [Gust],
    rngs: &mut [Rng],
) {
    let d = &sh.cfg.disturbance;
    if !d.is_active() {
        return;
    }
    for i in 0..sh.n() {
        let kick = disturbance::step_events(d, &mut gusts[i], sh.cfg.sim.plan_dt, &mut rngs[i]);
        if status[i].flying() {
            rigid[i].v += kick;
        }
    }
}

/// What the integrate stage reads and writes of one fleet.
pub struct Flight<'a> {
    pub drones: &'a mut Drones,
    pub params: &'a [DroneParams],
    /// Changes whenever `params` are derived anew ([`next_stamp`]).
    pub stamp: u64,
    pub cmd: &'a Commands,
    pub world: &'a World,
}

/// Stage 3 — integrate: controller every `ctrl_every` substeps, motor lag, RK4, floor contact,
/// then the fall of drones that crashed in the air. Integrates several fleets at once (a
/// `None` is a fleet that does not step): their flying drones go through in packs, one per
/// SIMD lane of the run-time level (`crate::simd`), drones of different fleets sharing a pack.
/// Lanes never mix, so what a drone does depends neither on its pack-mates, nor on how fleets
/// are grouped, nor on the level.
/// `cache` keeps the packs' parameters from one call to the next (see [`PackCache`]); any
/// cache gives the same results.
pub fn integrate(sh: &Shared, fleets: &mut [Option<Flight<'_>>], cache: &mut PackCache) {
    crate::simd::dispatch!(sh.cfg.sim.precision; integrate_packs(sh: &Shared, fleets: &mut [Option<Flight<'_>>], cache: &mut PackCache));
    for f in fleets.iter_mut().flatten() {
        fall(f.drones, sh.cfg.sim.plan_dt);
    }
}

/// The next flying drone (fleet j, drone i) in fleet-then-drone order.
struct Cursor {
    j: usize,
    i: usize,
}

impl Cursor {
    #[inline(always)]
    fn next(&mut self, fleets: &[Option<Flight<'_>>]) -> Option<(usize, usize)> {
        while self.j < fleets.len() {
            match &fleets[self.j] {
                Some(f) if self.i < f.drones.status.len() => {
                    let i = self.i;
                    self.i += 1;
                    if f.drones.status[i].flying() {
                        return Some((self.j, i));
                    }
                }
                _ => {
                    self.j += 1;
                    self.i = 0;
                }
            }
        }
        None
    }
}

/// How many values per drone the packs' parameters hold.
const PARAM_VALUES: usize = DYN_VALUES + CTRL_VALUES;

/// The parameters of the packs of the last [`integrate`] call, transposed (value r of lane k
/// of pack p at `rows[(p·R + r)·N + k]`), each lane keyed by its drone's fleet stamp and index.
/// Within an episode the same drones fill the same packs step after step, so their
/// parameters are read back in a few vector loads instead of gathered field by field per lane
/// (a tenth of the stage at 16 lanes). A key that differs (a fleet reset, a drone that
/// stopped flying and moved the others along) regathers that pack.
#[derive(Debug, Clone, Default)]
pub struct PackCache {
    lanes: usize,
    keys: Vec<(u64, usize)>,
    rows: Vec<f64>,
}

impl PackCache {
    /// Pack `p`'s parameters for lanes keyed `key` (`V::N` of them) with parameters `dps`.
    #[inline(always)]
    fn params<V: Lanes>(
        &mut self,
        p: usize,
        key: &[(u64, usize)],
        dps: &[&DroneParams],
    ) -> (PackParams<V>, PackCtrl<V>) {
        let n = V::N;
        if self.lanes != n {
            *self = Self {
                lanes: n,
                ..Self::default()
            };
        }
        let (ko, ro) = (p * n, p * n * PARAM_VALUES);
        if self.keys.len() < ko + n {
            // Never a fleet stamp (`next_stamp` counts up from 0).
            self.keys.resize(ko + n, (u64::MAX, 0));
            self.rows.resize(ro + n * PARAM_VALUES, 0.0);
        }
        let rows = &mut self.rows[ro..ro + n * PARAM_VALUES];
        if self.keys[ko..ko + n] != key[..n] {
            for (k, d) in dps[..n].iter().enumerate() {
                let values = PackParams::<V>::values(d)
                    .into_iter()
                    .chain(PackCtrl::<V>::values(d));
                for (r, x) in values.enumerate() {
                    rows[r * n + k] = x;
                }
            }
            self.keys[ko..ko + n].copy_from_slice(&key[..n]);
        }
        (
            PackParams::from_values(rows, n),
            PackCtrl::from_values(&rows[DYN_VALUES * n..], n),
        )
    }
}

/// A fresh stamp for a fleet whose drones' parameters were (re)derived: what [`PackCache`]
/// keys on. Unique in the process, so no two parameter sets share one.
pub fn next_stamp() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

#[inline(always)]
fn integrate_packs<V: Lanes>(
    sh: &Shared,
    fleets: &mut [Option<Flight<'_>>],
    cache: &mut PackCache,
) {
    let mut cursor = Cursor { j: 0, i: 0 };
    for p in 0.. {
        let mut lanes = [(0, 0); MAX_LANES];
        let mut len = 0;
        while len < V::N {
            match cursor.next(fleets) {
                Some(ji) => {
                    lanes[len] = ji;
                    len += 1;
                }
                None => break,
            }
        }
        if len == 0 {
            return;
        }
        integrate_pack::<V>(sh, fleets, &lanes[..len], cache, p);
    }
}

/// One pack of up to `V::N` flying drones (fleet, drone) over the step's substeps, the
/// `pack_index`-th of the call.
#[inline(always)]
fn integrate_pack<V: Lanes>(
    sh: &Shared,
    fleets: &mut [Option<Flight<'_>>],
    lanes: &[(usize, usize)],
    cache: &mut PackCache,
    pack_index: usize,
) {
    let cfg = &sh.cfg;
    let t = &sh.timing;
    let dt = cfg.sim.sim_dt;
    let (kp, kv) = (V::splat(cfg.gains.kp()), V::splat(cfg.gains.kv()));
    let k_rate = V::splat(cfg.gains.rate_bandwidth);
    let lag = cfg.sim.motor_tau > 0.0;
    let lag_k = V::splat(if lag {
        1.0 - (-dt / cfg.sim.motor_tau).exp()
    } else {
        1.0
    });
    let rates_mode = cfg.sim.action_mode == ActionMode::ThrustRates;
    let len = lanes.len();
    let (pp, pc, p_d, f_ext, wind, rate_mask, any_rates, thrust_cmd, w_d, mut motors);
    let mut pack = Pack::<V> {
        x: [V::ZERO; 13],
        lo: [V::ZERO; 13],
    };
    {
        // Missing lanes repeat the last drone; their results are never read.
        let at = |k: usize| lanes[k.min(len - 1)];
        let fl = |k: usize| fleets[at(k).0].as_ref().expect("a cursor lane");
        // One pass over the pack's drones into transposed rows (value c of lane k at
        // `row[c][k]`): each lane vector is then one contiguous row, converted to the lanes'
        // precision in a few vector instructions. Plain loops, not `std::array::from_fn`,
        // which is not always inlined into the level's kernel.
        let mut state = [[0.0; MAX_LANES]; 13];
        let mut reference = [[0.0; MAX_LANES]; 3];
        let mut force = [[0.0; MAX_LANES]; 3];
        let mut air = [[0.0; MAX_LANES]; 3];
        let mut rates = [[0.0; MAX_LANES]; 3];
        let mut thrust = [0.0; MAX_LANES];
        let mut motor = [[0.0; MAX_LANES]; 4];
        let mut rate_lanes = [false; MAX_LANES];
        let mut dps: [&DroneParams; MAX_LANES] = [&fl(0).params[at(0).1]; MAX_LANES];
        let mut key = [(0, 0); MAX_LANES];
        for k in 0..V::N {
            let (f, i) = (fl(k), at(k).1);
            let dp = &f.params[i];
            dps[k] = dp;
            key[k] = (f.stamp, i);
            for (row, x) in state.iter_mut().zip(f.drones.rigid[i].flat()) {
                row[k] = x;
            }
            let (rate_thrust, rate_w) = f.cmd.rate_cmd[i];
            for c in 0..3 {
                reference[c][k] = f.cmd.reference[i][c];
                force[c][k] = f.world.gusts[i].accel[c] * dp.mass;
                air[c][k] = f.world.wind[c];
                rates[c][k] = rate_w[c];
            }
            thrust[k] = rate_thrust;
            for (row, x) in motor.iter_mut().zip(f.drones.motors[i].iter()) {
                row[k] = *x;
            }
            // Lanes on body-rate commands (active drones in the thrust_rates mode); a failing
            // drone lands under the position controller whatever the mode.
            rate_lanes[k] = rates_mode && f.drones.status[i] == Status::Active;
        }
        (pp, pc) = cache.params(pack_index, &key[..V::N], &dps[..V::N]);
        pack.set_rows(&state);
        p_d = PackPoint::<V>::from_rows(&reference);
        f_ext = array(|c| V::from_row(&force[c]));
        wind = array(|c| V::from_row(&air[c]));
        any_rates = rate_lanes[..len].iter().any(|&r| r);
        rate_mask = V::mask_from(|k| rate_lanes[k]);
        thrust_cmd = V::from_row(&thrust);
        w_d = array(|c| V::from_row(&rates[c]));
        motors = array(|m| V::from_row(&motor[m]));
    }
    let mut mcmd = motors;
    let mut u = control::applied_wrench_pack(&motors, &pc);
    let mut contact: [Option<(RigidState, bool)>; MAX_LANES] = [None; MAX_LANES];
    let mut ctrl_in = 0;
    for _ in 0..t.substeps {
        // A countdown rather than `k % ctrl_every`: no integer division per substep.
        if ctrl_in == 0 {
            ctrl_in = t.ctrl_every;
            let e_p = pack.position_error(&p_d);
            let mut w = control::position_control_pack(&pack.x, &e_p, kp, kv, &pc);
            if any_rates {
                let tr = control::rate_torque_pack(&pack.x, &w_d, k_rate, &pc);
                w.thrust = V::blend(rate_mask, thrust_cmd, w.thrust);
                for c in 0..3 {
                    w.torque[c] = V::blend(rate_mask, tr[c], w.torque[c]);
                }
            }
            mcmd = control::motor_commands_pack(&w, &pc);
            if !lag {
                motors = mcmd;
                u = control::applied_wrench_pack(&motors, &pc);
            }
        }
        ctrl_in -= 1;
        if lag {
            motors = control::motor_lag_pack(&motors, &mcmd, lag_k);
            u = control::applied_wrench_pack(&motors, &pc);
        }
        pack = dynamics::rk4_pack(&pack, &u, &f_ext, &wind, &pp, dt);
        if V::any(pack.x[2].le(V::ZERO)) {
            // Floor contact: a soft touch is a landing, anything else a crash (SPEC §2).
            for (k, slot) in contact.iter_mut().enumerate().take(len) {
                let s = pack.lane(k);
                if slot.is_none() && s.p.z <= 0.0 {
                    let soft = s.v.norm() <= cfg.termination.landing_speed;
                    *slot = Some((s, soft));
                }
            }
            if contact[..len].iter().all(Option::is_some) {
                break;
            }
        }
    }
    // Read back transposed, a row per component (one store per lane vector).
    let mut rows = [[0.0; MAX_LANES]; 13];
    pack.rows_into(&mut rows);
    let motor_rows: [[f64; MAX_LANES]; 4] = std::array::from_fn(|m| motors[m].lanes());
    for (k, &(j, i)) in lanes.iter().enumerate() {
        let drones = &mut *fleets[j].as_mut().expect("a cursor lane").drones;
        match contact[k] {
            Some((mut s, soft)) => {
                drones.status[i] = if soft {
                    Status::Landed
                } else {
                    Status::Crashed
                };
                s.p.z = 0.0;
                s.v = Vector3::zeros();
                s.w = Vector3::zeros();
                drones.rigid[i] = s;
                drones.motors[i] = Vector4::zeros();
            }
            None => {
                let s = RigidState::from_column(&rows, k);
                let m = Vector4::from_fn(|m, _| motor_rows[m][k]);
                if finite_state(&s) && m.iter().all(|x| x.is_finite()) {
                    drones.rigid[i] = s;
                    drones.motors[i] = m;
                } else {
                    // Quarantine: a state that overflowed (an extreme gust, say) must
                    // never reach an observation. The drone crashes where it was at the
                    // start of the step (its state is written only here), motors off, and
                    // falls from there.
                    let mut s = drones.rigid[i];
                    s.v = Vector3::zeros();
                    s.w = Vector3::zeros();
                    drones.rigid[i] = s;
                    drones.motors[i] = Vector4::zeros();
                    drones.status[i] = Status::Crashed;
                }
            }
        }
    }
}

fn finite_state(s: &RigidState) -> bool {
    s.p.iter()
        .chain(s.v.iter())
        .chain(s.w.iter())
        .all(|x| x.is_finite())
        && [s.q.w, s.q.i, s.q.j, s.q.k].iter().all(|x| x.is_finite())
}

/// A drone that crashed in the air (tilt, arena, quarantine) is an unpowered body: it falls
/// under gravity over the step and then lies on the floor (SPEC §2). Not active, so it is in
/// nobody's cost; not flying, so it is neither controlled nor disturbed.
fn fall(drones: &mut Drones, dt: f64) {
    for (s, st) in drones.rigid.iter_mut().zip(&drones.status) {
        if *st != Status::Crashed || s.p.z <= 0.0 {
            continue;
        }
        let g = crate::params::G;
        let z = s.p.z + s.v.z * dt - 0.5 * g * dt * dt;
        if z <= 0.0 {
            s.p.z = 0.0;
            s.v = Vector3::zeros();
            s.w = Vector3::zeros();
        } else {
            s.p += Vector3::new(s.v.x * dt, s.v.y * dt, 0.0);
            s.p.z = z;
            s.v.z -= g * dt;
        }
    }
}

/// Stage 4 — events: the clock, scheduled failures, crashes (arena, tilt), the target's
/// motion.
pub fn events(
    sh: &Shared,
    clock: &mut Clock,
    drones: &mut Drones,
    reference: &mut [Vector3<f64>],
    target: &mut TargetState,
    rng: &mut Rng,
) {
    let cfg = &sh.cfg;
    let t0 = clock.time;
    clock.step_count += 1;
    clock.time = clock.step_count as f64 * cfg.sim.plan_dt;
    for f in &cfg.failures {
        // Fires on the step whose interval (t0, t] holds the failure time (t = 0 included).
        let due = (f.time > t0 || (f.time == 0.0 && clock.step_count == 1))
            && f.time <= clock.time + 1e-9;
        if due && drones.status[f.agent] == Status::Active {
            drones.status[f.agent] = Status::Failing;
            reference[f.agent] = drones.rigid[f.agent].p;
        }
    }
    let term = &cfg.termination;
    let w = term.arena_half_width;
    for i in 0..sh.n() {
        if !drones.status[i].flying() {
            continue;
        }
        let s = &mut drones.rigid[i];
        // Written as "not inside" so that NaN counts as outside.
        let inside = s.p.x.abs() <= w && s.p.y.abs() <= w && s.p.z <= term.ceiling;
        let upright = dynamics::cos_tilt(&s.q) >= sh.cos_crash;
        if !inside || !upright {
            drones.status[i] = Status::Crashed;
            s.v = Vector3::zeros();
            s.w = Vector3::zeros();
            drones.motors[i] = Vector4::zeros();
        }
    }
    target.set_time(&cfg.target, clock.time, cfg.sim.plan_dt, rng);
}

/// Up to this many neighbour slots an agent keeps its K nearest in a sorted buffer as it meets
/// them (one comparison rejects a candidate farther than the K-th so far); above it, it
/// collects everyone in range and selects.
const SORTED_SLOTS_MAX: usize = 8;

/// An agent's first neighbour search reaches this much farther than its K-th nearest was a
/// step earlier (neighbours move less than that in one period, as a rule).
const REACH_SLACK: f64 = 1.25;

/// A neighbour candidate (distance d, index j) as one integer that orders as (d, j) does:
/// nearer first, ties by index. d passed `d ≤ l`, so it is finite and never −0 (a square root
/// of a sum of squares), where its bits order exactly as `total_cmp` orders the values.
#[inline]
fn nearness(d: f64, j: usize) -> u128 {
    (u128::from(d.to_bits()) << 64) | j as u128
}

fn from_nearness(c: u128) -> (f64, usize) {
    (f64::from_bits((c >> 64) as u64), c as u64 as usize)
}

/// A standard normal draw from the comm model's counters (Box–Muller on two hashed uniforms).
fn comm_gauss(key: u64, step: u64, link: u64, axis: u64) -> f64 {
    let u1 = rng::unit(key ^ 0x006e_6f69_7365, step, link, 2 * axis);
    let u2 = rng::unit(key ^ 0x006e_6f69_7365, step, link, 2 * axis + 1);
    (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Who may be within `radius` of `p`: everyone in a small fleet (which [`observe`] does not
/// index), else the grid's answer.
#[inline(always)]
fn candidates<'g>(grid: &'g mut Grid, n: usize, p: &Vector3<f64>, radius: f64) -> &'g [u32] {
    if n < GRID_MIN {
        &SCAN[..n]
    } else {
        grid.within(p, radius)
    }
}

/// Where agent i sees neighbour j, relative to itself: `rel` (x_j − x_i as heard) plus the
/// configured noise of this link and period.
#[inline]
fn reported(
    sh: &Shared,
    st: &FleetState,
    i: usize,
    j: usize,
    mut rel: Vector3<f64>,
) -> Vector3<f64> {
    let comm = &sh.cfg.comm;
    if comm.range_noise > 0.0 {
        let (step, link) = (st.clock.step_count as u64, (i * sh.n() + j) as u64);
        for (axis, x) in rel.iter_mut().enumerate() {
            *x += comm.range_noise * comm_gauss(st.rng.comm, step, link, axis as u64);
        }
    }
    rel
}

/// The K nearest neighbours agent i hears (SPEC §10: within range l of its position `pi`, not
/// dropped this period, and reported within l), nearest first with ties broken by index, as
/// (distance, index) into the scratch's `candidates`. The result depends neither on the grid's
/// visiting order nor on the search radius tried first.
fn nearest_heard(sh: &Shared, st: &FleetState, i: usize, pi: &Vector3<f64>, sc: &mut Scratch) {
    let comm = &sh.cfg.comm;
    let range = comm.range;
    let step = st.clock.step_count as u64;
    let k = sh.layout.slots;
    let (hp, cand) = (&sc.heard_p, &mut sc.candidates);
    // Whether j is heard within `radius`, at distance d. Written as "not within" so that a
    // NaN distance is out of range; a lost message (per link, per period) hides the
    // neighbour this period. With range noise, a neighbour reported beyond l is out of E_i
    // (eq. 1) as every planner's cost sees it, so it takes no slot either.
    let heard = |j: usize, radius: f64| {
        let rel = hp[j] - pi;
        let d = metrics::dist(&rel, sh.planar);
        let lost = |j: usize| {
            comm.dropout > 0.0 && rng::unit(st.rng.comm, step, i as u64, j as u64) < comm.dropout
        };
        let reported_near = |j: usize| {
            comm.range_noise == 0.0
                || metrics::dist(&reported(sh, st, i, j, rel), sh.planar) <= range
        };
        (j != i && d <= radius && !lost(j) && reported_near(j)).then_some(d)
    };
    cand.clear();
    if k > SORTED_SLOTS_MAX {
        // Many slots: everyone in range, the K nearest selected in O(m), then sorted.
        let nearest = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        for &j in candidates(&mut sc.grid, sh.n(), pi, range) {
            if let Some(d) = heard(j as usize, range) {
                cand.push((d, j as usize));
            }
        }
        if cand.len() > k {
            cand.select_nth_unstable_by(k - 1, nearest);
            cand.truncate(k);
        }
        cand.sort_unstable_by(nearest);
        return;
    }
    // Few slots (the default K ≤ 6). In a fleet large enough for the grid, search first within
    // the reach that held the K nearest last step (a little more): if K neighbours are found
    // there, nobody farther can be among the K nearest; if not, search the whole range l.
    let hinted = sh.n() >= GRID_MIN;
    let mut radius = if hinted {
        sc.reach[i].min(range)
    } else {
        range
    };
    // The K nearest so far, in order: `best[..kept]`.
    let best = &mut sc.best;
    let mut kept;
    loop {
        kept = 0;
        for &j in candidates(&mut sc.grid, sh.n(), pi, radius) {
            let Some(d) = heard(j as usize, radius) else {
                continue;
            };
            let c = nearness(d, j as usize);
            if kept == k && (k == 0 || c >= best[k - 1]) {
                continue;
            }
            // One step of an insertion sort; when full, the worst falls off the end.
            let mut at = kept.min(k - 1);
            while at > 0 && c < best[at - 1] {
                best[at] = best[at - 1];
                at -= 1;
            }
            best[at] = c;
            kept += usize::from(kept < k);
        }
        if kept == k || radius >= range {
            break;
        }
        radius = range;
    }
    if hinted {
        sc.reach[i] = match best[..kept].last() {
            Some(&c) if kept == k => REACH_SLACK * from_nearness(c).0,
            _ => range,
        };
    }
    cand.extend(best[..kept].iter().map(|&c| from_nearness(c)));
}

/// Agent i's local view into the scratch view: its own state relative to the target, and the
/// K nearest neighbours it hears (SPEC §10: within range l, not dropped this period, as they
/// were `comm.latency` periods ago, their reported position with the configured noise). The
/// scratch's `heard_*` and grid hold this step's broadcast (see [`observe`]).
/// Each neighbour's slot of the agent's observation `slots` (the row after the own block) is
/// written as the neighbour is found, from the values in registers: read back from the view's
/// fresh stores, it stalled on store forwarding.
fn build_view(sh: &Shared, st: &FleetState, i: usize, scratch: &mut Scratch, slots: &mut [f32]) {
    let n = sh.n();
    let rigid = &st.drones.rigid;
    let pi = rigid[i].p;
    let vi = rigid[i].v;
    nearest_heard(sh, st, i, &pi, scratch);
    let v = &mut scratch.view;
    let target = &st.world.target;
    v.to_target = target.position - pi;
    v.velocity = vi;
    v.target_velocity = target.velocity;
    v.target_distance = sh.cfg.geometry.target_distance;
    v.last_h = st.cmd.last_h[i];
    v.neighbours.clear();
    for &(_, j) in &scratch.candidates {
        let nb = Neighbour {
            rel_pos: reported(sh, st, i, j, scratch.heard_p[j] - pi),
            rel_vel: scratch.heard_v[j] - vi,
            desired: sh.desired[i * n + j],
            alive: scratch.heard_active[j],
        };
        let k = v.neighbours.len();
        write_slot(
            &nb,
            &mut slots[k * ObsLayout::SLOT..(k + 1) * ObsLayout::SLOT],
        );
        v.neighbours.push(nb);
    }
    slots[v.neighbours.len() * ObsLayout::SLOT..].fill(0.0);
}

/// Stage 6 — observe: each agent's observation row, its local cost Λ_i(0) and whether that is
/// inside its dead-band (0 and false for the agents that are not active).
pub fn observe(
    sh: &Shared,
    st: &FleetState,
    obs: &mut [f32],
    cost: &mut [f64],
    dead_band: &mut [bool],
    scratch: &mut Scratch,
) {
    let o_dim = sh.obs_dim();
    match st.heard.front() {
        Some(b) => {
            scratch.heard_p.copy_from_slice(&b.p);
            scratch.heard_v.copy_from_slice(&b.v);
            scratch.heard_active.copy_from_slice(&b.active);
        }
        None => {
            for (k, r) in st.drones.rigid.iter().enumerate() {
                scratch.heard_p[k] = r.p;
                scratch.heard_v[k] = r.v;
                scratch.heard_active[k] = st.drones.status[k] == Status::Active;
            }
        }
    }
    if sh.n() >= GRID_MIN {
        scratch.grid.build(&scratch.heard_p, sh.cfg.comm.range);
    }
    for i in 0..sh.n() {
        let row = &mut obs[i * o_dim..(i + 1) * o_dim];
        let (own, slots) = row.split_at_mut(ObsLayout::OWN);
        build_view(sh, st, i, scratch, slots);
        write_own(st, i, sh.cfg.geometry.target_distance, own);
        (cost[i], dead_band[i]) = if st.drones.status[i] == Status::Active {
            let c = cost::local_cost(
                &scratch.view,
                &Vector3::zeros(),
                &sh.planner.cost,
                sh.planar,
            );
            (c, c < sh.planner.cost.lambda_min)
        } else {
            (0.0, false)
        };
    }
}

/// Stage 7 — metrics (SPEC §7, §10): D_T, D_I, d_min, E_F of the live agents, collisions of
/// the drones in the air (a failing member is a body until it lands); marks each agent that is
/// part of a colliding pair.
pub fn metrics(
    sh: &Shared,
    drones: &Drones,
    params: &[DroneParams],
    target: &TargetState,
    collided: &mut [bool],
    scratch: &mut Scratch,
) -> Metrics {
    for i in 0..sh.n() {
        scratch.pos[i] = drones.rigid[i].p;
        scratch.alive[i] = drones.status[i] == Status::Active;
        scratch.body[i] = drones.status[i].flying();
        scratch.radius[i] = params[i].body_radius;
    }
    let fleet = metrics::Fleet {
        alive: &scratch.alive,
        body: &scratch.body,
        radius: &scratch.radius,
        ring: &sh.ring,
        target: &target.position,
        planar: sh.planar,
        range: sh.cfg.comm.range,
    };
    metrics::compute(&scratch.pos, &fleet, &mut scratch.grid, collided)
}

/// Stage 8 — reward: −scale·Λ_i(0) − effort and speed terms − penalties for live agents; a
/// crash costs once (on the step it happens). Terminated = no longer active.
pub fn reward(
    sh: &Shared,
    st: &FleetState,
    was_active: &[bool],
    collided: &[bool],
    cost: &[f64],
    reward: &mut [f32],
    terminated: &mut [bool],
) {
    let r_cfg = &sh.cfg.reward;
    for i in 0..sh.n() {
        let mut r = 0.0;
        match st.drones.status[i] {
            Status::Active => {
                r -= r_cfg.scale * cost[i];
                // Off by default (the paper's cost only); a small effort/speed cost makes a
                // learned policy settle on the ring instead of drifting along it.
                r -= r_cfg.action_penalty * st.cmd.action_norm[i];
                r -= r_cfg.speed_penalty * st.drones.rigid[i].v.norm();
                if collided[i] {
                    r -= r_cfg.collision_penalty;
                }
            }
            Status::Crashed if was_active[i] => r -= r_cfg.crash_penalty,
            _ => {}
        }
        reward[i] = r as f32;
        terminated[i] = st.drones.status[i] != Status::Active;
    }
}

/// Stage 9 — terminate: truncation at the episode's end, and whether the episode is over
/// (time up, or no agent left active). Returns `done`.
pub fn terminate(sh: &Shared, clock: &Clock, terminated: &[bool], truncated: &mut [bool]) -> bool {
    let time_up = clock.step_count >= sh.timing.max_steps;
    for (tr, te) in truncated.iter_mut().zip(terminated) {
        *tr = time_up && !te;
    }
    time_up || terminated.iter().all(|t| *t)
}

fn put3<const M: usize>(block: &mut [f32; M], o: usize, x: &Vector3<f64>) {
    block[o] = x.x as f32;
    block[o + 1] = x.y as f32;
    block[o + 2] = x.z as f32;
}

/// Write agent i's own block of its observation row from the state (the values
/// [`build_view`] puts in the view, read from where they live rather than from the view's
/// fresh stores), as a fixed-size array copied in once (constant offsets, no bounds checks).
fn write_own(st: &FleetState, i: usize, target_distance: f64, dst: &mut [f32]) {
    let s = &st.drones.rigid[i];
    let target = &st.world.target;
    let mut own = [0.0f32; ObsLayout::OWN];
    put3(&mut own, ObsLayout::TARGET_OFFSET, &(target.position - s.p));
    put3(&mut own, ObsLayout::VELOCITY, &s.v);
    let q = &s.q;
    own[ObsLayout::ATTITUDE] = q.w as f32;
    own[ObsLayout::ATTITUDE + 1] = q.i as f32;
    own[ObsLayout::ATTITUDE + 2] = q.j as f32;
    own[ObsLayout::ATTITUDE + 3] = q.k as f32;
    put3(&mut own, ObsLayout::ANGULAR_VELOCITY, &s.w);
    put3(&mut own, ObsLayout::TARGET_VELOCITY, &target.velocity);
    own[ObsLayout::TARGET_DISTANCE] = target_distance as f32;
    put3(&mut own, ObsLayout::LAST_H, &st.cmd.last_h[i]);
    dst.copy_from_slice(&own);
}

/// Write one neighbour slot of an observation row.
fn write_slot(nb: &Neighbour, dst: &mut [f32]) {
    let mut slot = [0.0f32; ObsLayout::SLOT];
    put3(&mut slot, ObsLayout::SLOT_REL_POS, &nb.rel_pos);
    put3(&mut slot, ObsLayout::SLOT_REL_VEL, &nb.rel_vel);
    slot[ObsLayout::SLOT_DESIRED] = nb.desired as f32;
    slot[ObsLayout::SLOT_ALIVE] = f32::from(u8::from(nb.alive));
    slot[ObsLayout::SLOT_VALID] = 1.0;
    dst.copy_from_slice(&slot);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{Failure, Precision};
    use crate::scenario;

    /// The integrate stage on one fleet.
    fn integrate_one(
        sh: &Shared,
        drones: &mut Drones,
        params: &[DroneParams],
        cmd: &Commands,
        world: &World,
    ) {
        integrate(
            sh,
            &mut [Some(Flight {
                drones,
                params,
                stamp: next_stamp(),
                cmd,
                world,
            })],
            &mut PackCache::default(),
        );
    }

    /// The metrics stage on a whole state of three drones, with the collision marks.
    fn run_metrics(sh: &Shared, st: &FleetState, params: &[DroneParams]) -> (Metrics, Vec<bool>) {
        let mut collided = vec![false; 3];
        let mut sc = Scratch::new(3, 2);
        let m = metrics(
            sh,
            &st.drones,
            params,
            &st.world.target,
            &mut collided,
            &mut sc,
        );
        (m, collided)
    }

    /// The events stage on a whole state.
    fn run_events(sh: &Shared, s: &mut FleetState) {
        events(
            sh,
            &mut s.clock,
            &mut s.drones,
            &mut s.cmd.reference,
            &mut s.world.target,
            &mut s.rng.scenario,
        );
    }

    fn shared(name: &str, n: usize) -> Shared {
        Shared::new(scenario::config(name, n).unwrap()).unwrap()
    }

    /// A fleet of `n` at the start of an episode of scenario `name`.
    fn fleet(sh: &Shared, seed: u64) -> (FleetState, Vec<DroneParams>) {
        let mut st = FleetState::new(sh.n(), seed, 0);
        let mut params = Vec::new();
        reset_episode(sh, &mut st, &mut params);
        (st, params)
    }

    #[test]
    fn reset_episode_draws_valid_starts_from_the_stream() {
        let mut cfg = scenario::config("fixed_target", 7).unwrap();
        cfg.randomize.mass = 0.2;
        let sh = Shared::new(cfg).unwrap();
        let (a, pa) = fleet(&sh, 3);
        let (b, _) = fleet(&sh, 3);
        let (c, _) = fleet(&sh, 4);
        assert_eq!(a, b, "same seed, same episode");
        assert_ne!(a.drones.rigid, c.drones.rigid, "another seed, other starts");
        let w = sh.cfg.start.half_width;
        for (i, r) in a.drones.rigid.iter().enumerate() {
            assert!(r.p.x.abs() <= w && r.p.y.abs() <= w && r.p.z == sh.cfg.sim.altitude);
            for s in &a.drones.rigid[i + 1..] {
                assert!((r.p - s.p).norm() >= sh.cfg.start.min_separation);
            }
            let m = pa[i].mass / Airframe::ardrone2().mass;
            assert!((0.8..=1.2).contains(&m) && m != 1.0, "mass scale {m}");
            assert!((a.drones.motors[i].sum() - pa[i].hover_thrust()).abs() < 1e-12);
        }
        assert_eq!(a.clock.step_count, 0);
        assert!(a.drones.status.iter().all(|s| *s == Status::Active));
    }

    #[test]
    fn act_holds_the_displacement_and_lands_failing_members() {
        let sh = shared("fixed_target", 3);
        let (mut st, params) = fleet(&sh, 0);
        st.drones.status[1] = Status::Failing;
        st.drones.status[2] = Status::Landed;
        let before = st.cmd.clone();
        // Agent 0 asks for (+1, −2): clipped to (+1, −1) → h = (0.4, −0.4).
        let actions = [1.0, -2.0, 0.5, 0.5, 0.3, 0.3];
        act(&sh, &actions, &st.drones, &params, &mut st.cmd);
        let p0 = st.drones.rigid[0].p;
        let y = st.cmd.reference[0];
        assert!((y.x - (p0.x + 0.4)).abs() < 1e-12 && (y.y - (p0.y - 0.4)).abs() < 1e-12);
        assert_eq!(y.z, sh.cfg.sim.altitude, "2-D planning holds the altitude");
        assert!((st.cmd.action_norm[0] - 2f64.sqrt()).abs() < 1e-12);
        // The failing member descends from its reference at the descent speed, in place.
        let p1 = st.drones.rigid[1].p;
        let dz = sh.cfg.termination.failure_descent_speed * sh.cfg.sim.plan_dt;
        assert!((st.cmd.reference[1].z - (before.reference[1].z - dz)).abs() < 1e-12);
        assert_eq!(st.cmd.reference[1].xy(), p1.xy());
        assert_eq!(st.cmd.action_norm[1], 0.0);
        assert_eq!(
            st.cmd.reference[2], before.reference[2],
            "landed: untouched"
        );
    }

    #[test]
    fn disturb_kicks_flying_drones_and_always_advances_streams() {
        let mut cfg = scenario::config("disturbance", 3).unwrap();
        cfg.disturbance.impulse_rate = 1e3; // a kick every step (1 − e⁻¹⁰⁰)
        let sh = Shared::new(cfg).unwrap();
        let (mut st, _) = fleet(&sh, 1);
        st.drones.status[2] = Status::Landed;
        let v0: Vec<_> = st.drones.rigid.iter().map(|r| r.v).collect();
        let mut twin = st.rng.disturbance.clone();
        disturb(
            &sh,
            &st.drones.status,
            &mut st.drones.rigid,
            &mut st.world.gusts,
            &mut st.rng.disturbance,
        );
        assert!(st.drones.rigid[0].v != v0[0] && st.drones.rigid[1].v != v0[1]);
        assert_eq!(st.drones.rigid[2].v, v0[2], "a landed drone is not kicked");
        // Every stream moved by the same number of draws, landed or not.
        let mut g = [Gust::default(); 3];
        for i in 0..3 {
            disturbance::step_events(&sh.cfg.disturbance, &mut g[i], 0.1, &mut twin[i]);
        }
        assert_eq!(twin, st.rng.disturbance);
    }

    #[test]
    fn integrate_hovers_at_the_reference_and_detects_the_floor() {
        // f64 lanes hold the reference to rounding; f32 lanes to a bounded offset: their
        // thrust balances gravity to ~1e-7 relative, and the drone settles 0.4 µm away and
        // stays there (the same after 30 s as after 1000 s, benches/precision_study.py).
        for (precision, steps, tol) in [
            (Precision::F64, 10, 1e-9),
            (Precision::F32, 10, 1e-6),
            (Precision::F32, 300, 1e-6),
        ] {
            let mut cfg = scenario::config("fixed_target", 3).unwrap();
            cfg.sim.precision = precision;
            let sh = Shared::new(cfg).unwrap();
            let (mut st, params) = fleet(&sh, 2);
            let p0 = st.drones.rigid[0].p;
            // Agent 1 falls onto the floor fast (a crash), agent 2 is already landed.
            st.drones.rigid[1].p.z = 0.01;
            st.drones.rigid[1].v.z = -3.0;
            st.drones.status[2] = Status::Landed;
            let landed = st.drones.rigid[2];
            for _ in 0..steps {
                integrate_one(&sh, &mut st.drones, &params, &st.cmd, &st.world);
            }
            let drift = (st.drones.rigid[0].p - p0).norm();
            assert!(
                drift < tol,
                "{precision:?}: hover drifted {drift} m in {steps} steps"
            );
            assert_eq!(st.drones.status[1], Status::Crashed);
            assert_eq!(st.drones.rigid[1].p.z, 0.0);
            assert_eq!(
                st.drones.rigid[2], landed,
                "landed drones are not integrated"
            );
        }
    }

    #[test]
    fn broadcast_keeps_the_last_latency_plus_one_states() {
        let mut cfg = scenario::config("fixed_target", 3).unwrap();
        cfg.comm.latency = 2;
        let sh = Shared::new(cfg).unwrap();
        let (mut st, _) = fleet(&sh, 0);
        assert_eq!(st.heard.len(), 3, "filled with the initial state");
        let p0 = st.drones.rigid[0].p;
        assert!(st.heard.iter().all(|b| b.p[0] == p0));
        for k in 1..=4 {
            st.drones.rigid[0].p.x = p0.x + k as f64;
            st.drones.status[2] = if k >= 3 {
                Status::Crashed
            } else {
                Status::Active
            };
            broadcast(&st.drones, &mut st.heard);
            assert_eq!(st.heard.len(), 3);
            // The oldest entry, which agents hear, is from two periods ago.
            let want = p0.x + (k as f64 - 2.0).max(0.0);
            assert_eq!(
                st.heard.front().unwrap().p[0].x,
                want,
                "after {k} broadcasts"
            );
        }
        assert!(st.heard.back().unwrap().active[..2].iter().all(|a| *a));
        assert!(!st.heard.back().unwrap().active[2]);
        assert!(
            st.heard.front().unwrap().active[2],
            "the crash is heard two periods late"
        );
        // Without latency nothing is kept (agents hear the current state).
        let sh0 = shared("fixed_target", 3);
        let (mut s0, _) = fleet(&sh0, 0);
        broadcast(&s0.drones, &mut s0.heard);
        assert!(s0.heard.is_empty());
    }

    #[test]
    fn events_advance_the_clock_fire_failures_and_crash_drones() {
        let mut cfg = scenario::config("fixed_target", 3).unwrap();
        cfg.failures = vec![Failure {
            agent: 0,
            time: 0.2,
        }];
        let sh = Shared::new(cfg).unwrap();
        let (mut st, _) = fleet(&sh, 0);
        st.drones.rigid[1].p.x = sh.cfg.termination.arena_half_width + 0.1;
        st.drones.rigid[2].q =
            *nalgebra::UnitQuaternion::from_euler_angles(1.5, 0.0, 0.0).quaternion();
        let s = &mut st;
        run_events(&sh, s);
        assert_eq!((s.clock.step_count, s.clock.time), (1, 0.1));
        assert_eq!(
            s.drones.status,
            [Status::Active, Status::Crashed, Status::Crashed]
        );
        run_events(&sh, s);
        assert_eq!(
            s.drones.status[0],
            Status::Failing,
            "fails in the step holding t = 0.2"
        );
        assert_eq!(s.cmd.reference[0], s.drones.rigid[0].p);
    }

    /// Each agent's neighbour slots, as (x_j − x_i) rounded to f32 like the observation.
    fn slots_of(sh: &Shared, obs: &[f32], i: usize) -> Vec<[f32; 3]> {
        let row = &obs[i * sh.obs_dim()..(i + 1) * sh.obs_dim()];
        (0..sh.layout.slots)
            .map(|k| &row[sh.layout.slot_offset(k)..])
            .take_while(|slot| slot[ObsLayout::SLOT_VALID] == 1.0)
            .map(|slot| [slot[0], slot[1], slot[2]])
            .collect()
    }

    #[test]
    fn observe_keeps_the_k_nearest_by_distance_then_index_whatever_the_scratch_holds() {
        // 48 agents on a 1 m lattice (distances tie exactly: 1, √2, 2, …), then the lattice
        // stretched 2.5×, so that the reach remembered from the first step holds fewer than K:
        // the stretched step must match a fresh scratch and a brute-force search.
        for slots in [0, 3, 6, 12] {
            let mut cfg = scenario::config("fixed_target", 48).unwrap();
            cfg.geometry.neighbour_slots = Some(slots);
            let sh = Shared::new(cfg).unwrap();
            let (mut st, _) = fleet(&sh, 0);
            let (n, z, o) = (sh.n(), sh.cfg.sim.altitude, sh.obs_dim());
            let mut warm = Scratch::new(n, slots);
            let (mut obs, mut cost, mut band) = (vec![0.0; n * o], vec![0.0; n], vec![false; n]);
            for spacing in [1.0, 2.5] {
                for (k, r) in st.drones.rigid.iter_mut().enumerate() {
                    // Indices not in lattice order, so ties are not broken by visiting order.
                    let cell = (k * 7) % n;
                    r.p = Vector3::new((cell % 8) as f64, (cell / 8) as f64, 0.0) * spacing;
                    r.p.z = z;
                }
                observe(&sh, &st, &mut obs, &mut cost, &mut band, &mut warm);
                let mut fresh_obs = vec![0.0; n * o];
                let mut fresh = Scratch::new(n, slots);
                observe(&sh, &st, &mut fresh_obs, &mut cost, &mut band, &mut fresh);
                assert_eq!(obs, fresh_obs, "K = {slots}, spacing {spacing}");
                let p: Vec<_> = st.drones.rigid.iter().map(|r| r.p).collect();
                for i in 0..n {
                    let mut want: Vec<(f64, usize)> = (0..n)
                        .filter(|&j| j != i)
                        .map(|j| ((p[j] - p[i]).xy().norm(), j))
                        .filter(|(d, _)| *d <= sh.cfg.comm.range)
                        .collect();
                    want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    let want: Vec<[f32; 3]> = want
                        .iter()
                        .take(slots)
                        .map(|&(_, j)| {
                            let r = p[j] - p[i];
                            [r.x as f32, r.y as f32, r.z as f32]
                        })
                        .collect();
                    assert_eq!(slots_of(&sh, &obs, i), want, "K = {slots}, agent {i}");
                }
            }
        }
    }

    #[test]
    fn observe_writes_own_block_nearest_neighbours_and_cost() {
        let mut cfg = scenario::config("fixed_target", 4).unwrap();
        cfg.geometry.neighbour_slots = Some(3);
        let sh = Shared::new(cfg).unwrap();
        let (mut st, _) = fleet(&sh, 0);
        let z = sh.cfg.sim.altitude;
        let at = [(0.0, 0.0), (1.0, 0.0), (0.0, 2.0), (30.0, 0.0)];
        for (r, (x, y)) in st.drones.rigid.iter_mut().zip(at) {
            r.p = Vector3::new(x, y, z);
        }
        st.world.target.position = Vector3::new(3.0, 4.0, z);
        st.drones.status[3] = Status::Crashed;
        let o = sh.obs_dim();
        let mut obs = vec![0.0; 4 * o];
        let mut cost = vec![0.0; 4];
        let mut band = vec![true; 4];
        let mut sc = Scratch::new(4, 3);
        observe(&sh, &st, &mut obs, &mut cost, &mut band, &mut sc);
        let row = &obs[..o];
        assert_eq!(&row[0..3], &[3.0, 4.0, 0.0], "P_d − x_0");
        let slot = |k: usize| &row[sh.layout.slot_offset(k)..sh.layout.slot_offset(k) + 9];
        assert_eq!(&slot(0)[0..3], &[1.0, 0.0, 0.0], "nearest first");
        assert_eq!(&slot(1)[0..3], &[0.0, 2.0, 0.0]);
        assert_eq!(slot(0)[8], 1.0);
        assert!(
            slot(2).iter().all(|x| *x == 0.0),
            "agent 3 is beyond range l = 5 m"
        );
        let view = LocalView::from_obs(row, &sh.layout);
        let want = cost::local_cost(&view, &Vector3::zeros(), &sh.cfg.cost, true);
        assert!((cost[0] - want).abs() < 1e-6 * want.max(1.0));
        assert_eq!(cost[3], 0.0, "no cost for a crashed agent");
        assert_eq!(band, [cost[0] < 0.1, cost[1] < 0.1, cost[2] < 0.1, false]);
    }

    /// A 3-D planning fleet with drone 1 at `z1`, the others at the flight altitude.
    fn fleet_3d(z1: f64) -> (Shared, FleetState, Vec<DroneParams>) {
        let mut cfg = scenario::config("fixed_target", 3).unwrap();
        cfg.sim.planning_3d = true;
        let sh = Shared::new(cfg).unwrap();
        let (mut st, params) = fleet(&sh, 0);
        st.drones.rigid[1].p.z = z1;
        (sh, st, params)
    }

    #[test]
    fn act_in_3d_scales_a_z_by_h_max_caps_the_norm_and_holds_the_clearance() {
        let (sh, mut st, params) = fleet_3d(0.6);
        let (h_max, floor) = (sh.cfg.cost.h_max, sh.cfg.sim.min_altitude);
        assert_eq!((h_max, floor), (0.7, 0.5));
        // (1, 1, 1) → (0.4, 0.4, 0.7), norm 0.906, scaled down to h_max; a_z = −1 from 0.6 m
        // would go to −0.1 m: held at the clearance; a_z = 1 climbs h_max (not 0.4 m).
        let actions = [1.0, 1.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0];
        act(&sh, &actions, &st.drones, &params, &mut st.cmd);
        let (p, cmd) = (|i: usize| st.drones.rigid[i].p, &st.cmd);
        let h0 = cmd.last_h[0];
        assert!((h0.norm() - h_max).abs() < 1e-12, "{h0}");
        assert!(
            (h0.z / h0.x - h_max / 0.4).abs() < 1e-12 && h0.x == h0.y,
            "{h0}"
        );
        assert!((cmd.reference[0] - (p(0) + h0)).norm() < 1e-12);
        assert_eq!(cmd.reference[1].z, floor);
        assert!((cmd.last_h[1] - Vector3::new(0.0, 0.0, floor - 0.6)).norm() < 1e-12);
        assert!((cmd.last_h[2] - Vector3::new(0.0, 0.0, h_max)).norm() < 1e-12);
        assert!((cmd.reference[2].z - (p(2).z + h_max)).abs() < 1e-12);
    }

    #[test]
    fn experts_3d_actions_round_trip_to_the_displacement_they_chose() {
        use crate::planner::{action_of, build, PlannerKind};
        use rand::SeedableRng;
        // Drone 1 inside the target's sphere, below it and just above the clearance: every
        // planner moves it out and down, so the floor binds.
        let (sh, mut st, params) = fleet_3d(0.55);
        st.world.target.position = Vector3::new(2.0, -1.0, sh.cfg.sim.altitude);
        st.drones.rigid[1].p = Vector3::new(2.3, -1.0, 0.55);
        let (n, o) = (sh.n(), sh.obs_dim());
        let mut obs = vec![0.0; n * o];
        let (mut cost, mut band) = (vec![0.0; n], vec![false; n]);
        let mut sc = Scratch::new(n, sh.layout.slots);
        observe(&sh, &st, &mut obs, &mut cost, &mut band, &mut sc);
        let c = &sh.cfg.cost;
        let mut lowest = f64::INFINITY;
        for kind in [PlannerKind::Pso, PlannerKind::Apf, PlannerKind::Mpc] {
            let planner = build(kind, &sh.planner).unwrap();
            let mut chosen = Vec::new();
            let mut actions = vec![0.0f32; n * 3];
            for i in 0..n {
                let view = LocalView::from_obs(&obs[i * o..(i + 1) * o], &sh.layout);
                let h = planner.plan(&view, &mut crate::rng::Rng::seed_from_u64(i as u64));
                action_of(&h, c.h_box, c.h_max, &mut actions[i * 3..(i + 1) * 3]);
                chosen.push(h);
            }
            let mut cmd = st.cmd.clone();
            act(&sh, &actions, &st.drones, &params, &mut cmd);
            for (i, h) in chosen.iter().enumerate() {
                // Equal up to the f32 action (and the f32 observation the floor is read from).
                let err = (cmd.last_h[i] - h).norm();
                assert!(
                    err < 1e-6,
                    "{kind:?} agent {i}: chose {h}, the env holds {}",
                    cmd.last_h[i]
                );
                assert!(h.norm() <= c.h_max + 1e-12, "{kind:?}: {h}");
                let y = st.drones.rigid[i].p.z + h.z;
                assert!(
                    y >= sh.cfg.sim.min_altitude - 1e-6,
                    "{kind:?} agent {i}: {y}"
                );
                lowest = lowest.min(y);
            }
        }
        // The target pulls drone 1 down to the clearance: some planner presses against it.
        assert!(lowest < sh.cfg.sim.min_altitude + 1e-6, "{lowest}");
    }

    #[test]
    fn metrics_of_a_known_formation() {
        let sh = shared("fixed_target", 3);
        let (mut st, params) = fleet(&sh, 0);
        let z = sh.cfg.sim.altitude;
        for (r, (x, y)) in st
            .drones
            .rigid
            .iter_mut()
            .zip([(3.0, 0.0), (0.0, 4.0), (0.3, 4.0)])
        {
            r.p = Vector3::new(x, y, z);
        }
        st.world.target.position = Vector3::new(0.0, 0.0, z);
        let (m, collided) = run_metrics(&sh, &st, &params);
        // A = (3, 0), B = (0, 4), C = (0.3, 4) around the origin; B and C 0.3 m apart, closer
        // than two body radii (0.4 m).
        let d_t = (3.0 + 4.0 + 0.3f64.hypot(4.0)) / 3.0;
        let d_i = (5.0 + 2.7f64.hypot(4.0) + 0.3) / 3.0;
        assert!((m.d_t - d_t).abs() < 1e-12, "D_T {} != {d_t}", m.d_t);
        assert!((m.d_i - d_i).abs() < 1e-12, "D_I {} != {d_i}", m.d_i);
        assert!((m.d_min - 0.3).abs() < 1e-12);
        assert_eq!(m.collisions, 1);
        assert_eq!(collided, [false, true, true]);
    }

    #[test]
    fn reward_and_terminate() {
        let sh = shared("fixed_target", 3);
        let (mut st, _) = fleet(&sh, 0);
        st.drones.status = vec![Status::Active, Status::Crashed, Status::Crashed];
        st.cmd.action_norm[0] = 0.5;
        let was_active = [true, true, false];
        let cost = [2.0, 0.0, 0.0];
        let collided = [true, false, false];
        let (mut r, mut term, mut trunc) = (vec![0.0; 3], vec![false; 3], vec![false; 3]);
        reward(&sh, &st, &was_active, &collided, &cost, &mut r, &mut term);
        let c = &sh.cfg.reward;
        assert_eq!(r[0], (-c.scale * 2.0 - c.collision_penalty) as f32);
        assert_eq!(r[1], -c.crash_penalty as f32, "crashing costs once");
        assert_eq!(r[2], 0.0, "already crashed: no cost");
        assert_eq!(term, [false, true, true]);
        st.clock.step_count = sh.timing.max_steps - 1;
        assert!(!terminate(&sh, &st.clock, &term, &mut trunc));
        assert_eq!(trunc, [false; 3]);
        st.clock.step_count = sh.timing.max_steps;
        assert!(terminate(&sh, &st.clock, &term, &mut trunc));
        assert_eq!(
            trunc,
            [true, false, false],
            "only the live agent is truncated"
        );
        st.clock.step_count = 1;
        assert!(
            terminate(&sh, &st.clock, &[true; 3], &mut trunc),
            "no agent left"
        );
    }

    #[test]
    fn a_live_drone_colliding_with_a_failing_member_counts_and_pays() {
        let sh = shared("fixed_target", 3);
        let (mut st, params) = fleet(&sh, 0);
        let z = sh.cfg.sim.altitude;
        for (r, x) in st.drones.rigid.iter_mut().zip([0.0, 0.24, 5.0]) {
            r.p = Vector3::new(x, 0.0, z);
        }
        st.drones.status[1] = Status::Failing;
        let (m, collided) = run_metrics(&sh, &st, &params);
        assert_eq!(
            m.collisions, 1,
            "the failing member is a body until it lands"
        );
        assert_eq!(collided, [true, true, false]);
        let (mut r, mut term) = (vec![0.0; 3], vec![false; 3]);
        reward(
            &sh, &st, &[true; 3], &collided, &[0.0; 3], &mut r, &mut term,
        );
        assert_eq!(r[0], -sh.cfg.reward.collision_penalty as f32);
        assert_eq!(r[1], 0.0, "the failing member is out of the reward");
    }

    #[test]
    fn a_tilt_crashed_drone_falls_and_lies_on_the_floor() {
        let sh = shared("fixed_target", 3);
        let (mut st, params) = fleet(&sh, 0);
        st.drones.rigid[2].q =
            *nalgebra::UnitQuaternion::from_euler_angles(1.5, 0.0, 0.0).quaternion();
        let xy = st.drones.rigid[2].p.xy();
        let s = &mut st;
        run_events(&sh, s);
        assert_eq!(s.drones.status[2], Status::Crashed);
        let z0 = s.drones.rigid[2].p.z;
        assert!(z0 > 0.5);
        let mut heights = Vec::new();
        for _ in 0..10 {
            integrate_one(&sh, &mut s.drones, &params, &s.cmd, &s.world);
            heights.push(s.drones.rigid[2].p.z);
        }
        // Free fall from 1 m takes 0.45 s: below after the first step, on the floor by the
        // fifth, and it stays there, where it crashed.
        assert!(heights[0] < z0 && heights[0] > 0.0, "{heights:?}");
        assert!(heights[4..].iter().all(|z| *z == 0.0), "{heights:?}");
        assert_eq!(s.drones.rigid[2].p.xy(), xy);
        assert_eq!(s.drones.rigid[2].v, Vector3::zeros());
        assert_eq!(s.drones.status[2], Status::Crashed);
    }

    #[test]
    fn a_non_finite_state_is_quarantined_as_a_crash() {
        let mut cfg = scenario::config("fixed_target", 3).unwrap();
        cfg.disturbance.gust_accel = 1e3;
        let sh = Shared::new(cfg).unwrap();
        let (mut st, params) = fleet(&sh, 0);
        let p1 = st.drones.rigid[1].p;
        // An overflowing force on drone 1 (beyond what the limits allow, as from a bug).
        st.world.gusts[1].accel = Vector3::new(f64::MAX, 0.0, 0.0);
        st.world.gusts[1].remaining = 1.0;
        integrate_one(&sh, &mut st.drones, &params, &st.cmd, &st.world);
        assert_eq!(st.drones.status[1], Status::Crashed);
        assert!(st.drones.rigid.iter().all(super::finite_state));
        assert_eq!(st.drones.rigid[1].p.xy(), p1.xy(), "crashed where it was");
        assert_eq!(st.drones.status[0], Status::Active, "the others fly on");
        // NaN slips past no check: a NaN position is outside the arena.
        st.drones.rigid[0].p.x = f64::NAN;
        let s = &mut st;
        run_events(&sh, s);
        assert_eq!(s.drones.status[0], Status::Crashed);
    }
}
