//! Airframes and simulation parameters (SPEC §2–§5). SI units throughout; every field says its
//! unit. `Config` is the whole user-facing configuration: scenarios fill in defaults, the user
//! overrides any field by name (see `python/`), and `Config::validate` rejects what cannot run.

use nalgebra::{Matrix4, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::limits::{check, check_count, short, MAX_C_OVER_SIGMA, MAX_EPISODE_STEPS, MAX_SUBSTEPS};
use crate::planner::apf::ApfParams;
use crate::planner::mpc::MpcParams;
use crate::planner::pso::PsoParams;
use crate::planner::{Floor, PlannerConfig};
pub use crate::simd::Precision;

/// Standard gravity, m/s². World gravity is (0, 0, −G) (SPEC §1).
pub const G: f64 = 9.81;

/// A named quadrotor parameter set (SPEC §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Airframe {
    /// Mass, kg.
    pub mass: f64,
    /// Principal moments of inertia (Jxx, Jyy, Jzz), kg·m².
    pub inertia: [f64; 3],
    /// Distance from the centre to each rotor, m (X configuration: rotors at ±45°).
    pub arm: f64,
    /// Rotor thrust coefficient (thrust = kf·speed²), in the airframe's speed unit.
    pub kf: f64,
    /// Rotor torque coefficient (drag torque = km·speed²); km/kf is the yaw torque per newton, m.
    pub km: f64,
    /// Total maximum thrust over weight (T_max = ratio·m·g), dimensionless.
    pub thrust_to_weight: f64,
    /// Tilt limit of the controller's desired attitude, degrees.
    pub tilt_limit_deg: f64,
    /// Radius used for collisions (a pair closer than twice this has collided), m.
    pub body_radius: f64,
    /// Linear air drag per axis (world frame), N·s/m, acting on the air-relative velocity.
    pub drag: [f64; 3],
}

impl Airframe {
    /// Parrot AR.Drone 2 (the paper's airframe; published system-identification values).
    pub fn ardrone2() -> Self {
        Self {
            mass: 0.429,
            inertia: [2.237568e-3, 2.985236e-3, 4.80374e-3],
            arm: 0.1785,
            kf: 8.048e-6,
            km: 2.423e-7,
            thrust_to_weight: 2.0,
            tilt_limit_deg: 20.0,
            body_radius: 0.2,
            drag: [0.05, 0.05, 0.05],
        }
    }

    /// Bitcraze Crazyflie 2.x (the airframe of gym-pybullet-drones' `cf2x`).
    pub fn cf2x() -> Self {
        Self {
            mass: 0.027,
            inertia: [1.4e-5, 1.4e-5, 2.17e-5],
            arm: 0.0397,
            kf: 3.16e-10,
            km: 7.94e-12,
            thrust_to_weight: 2.25,
            tilt_limit_deg: 20.0,
            body_radius: 0.06,
            drag: [0.009, 0.009, 0.009],
        }
    }

    pub const NAMES: [&'static str; 2] = ["ardrone2", "cf2x"];

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "ardrone2" => Ok(Self::ardrone2()),
            "cf2x" => Ok(Self::cf2x()),
            _ => Err(Error::config(format!(
                "unknown airframe {name:?}; valid airframes are: {}",
                Self::NAMES.join(", ")
            ))),
        }
    }

    fn validate(&self) -> Result<()> {
        positive("airframe.mass", self.mass)?;
        for (k, j) in self.inertia.iter().enumerate() {
            positive(&format!("airframe.inertia[{k}]"), *j)?;
        }
        positive("airframe.arm", self.arm)?;
        positive("airframe.kf", self.kf)?;
        non_negative("airframe.km", self.km)?;
        if !(self.thrust_to_weight > 1.0 && self.thrust_to_weight.is_finite()) {
            return Err(Error::config(format!(
                "airframe.thrust_to_weight = {} must be > 1 (the drone must be able to hover)",
                self.thrust_to_weight
            )));
        }
        in_range("airframe.tilt_limit_deg", self.tilt_limit_deg, 1.0, 80.0)?;
        positive("airframe.body_radius", self.body_radius)?;
        for (k, d) in self.drag.iter().enumerate() {
            non_negative(&format!("airframe.drag[{k}]"), *d)?;
        }
        Ok(())
    }
}

/// One drone's physical parameters with the derived quantities the hot path needs. Per drone,
/// so that domain randomisation of mass, inertia and thrust costs nothing extra.
///
/// `repr(C)` keeps the declared order: what every step reads of it once the integrate stage
/// keeps its packs (the mass for the gust force, the body radius for the metrics) shares the
/// first cache line.
#[derive(Debug, Clone)]
#[repr(C)]
pub struct DroneParams {
    pub mass: f64,
    pub body_radius: f64,
    /// 1/mass, 1/kg (the hot path multiplies instead of dividing).
    pub inv_mass: f64,
    pub inertia: Vector3<f64>,
    pub inv_inertia: Vector3<f64>,
    /// Per-motor thrust limit T_max/4, N.
    pub motor_max: f64,
    /// Total thrust limit T_max, N.
    pub thrust_max: f64,
    /// tan of the tilt limit.
    pub tan_tilt: f64,
    pub drag: Vector3<f64>,
    /// Motor first-order lag time constant, s (0 = instantaneous).
    pub motor_tau: f64,
    /// Mixer: motor thrusts → (F_th, τx, τy, τz).
    pub mix: Matrix4<f64>,
    /// Its inverse: desired wrench → motor thrusts.
    pub unmix: Matrix4<f64>,
    /// The inverse in closed form (the X mixer's rows are orthogonal): 1/(4·arm/√2) and
    /// 1/(4·km/kf).
    pub unmix_arm: f64,
    pub unmix_yaw: f64,
    /// Attitude-loop gains K_q = J ω_a², K_ω = 2ζ J ω_a (SPEC §3), per body axis.
    pub k_att: Vector3<f64>,
    pub k_rate: Vector3<f64>,
    /// (cos, sin) of half the desired heading ψ of the attitude loop (SPEC §3); ψ = 0 unless
    /// set with [`DroneParams::with_heading`].
    pub heading_half: [f64; 2],
}

impl DroneParams {
    /// Derive from an airframe, scaling mass, inertia and thrust for domain randomisation.
    pub fn new(
        af: &Airframe,
        gains: &Gains,
        motor_tau: f64,
        mass_scale: f64,
        inertia_scale: f64,
        thrust_scale: f64,
    ) -> Self {
        let mass = af.mass * mass_scale;
        let inertia = Vector3::from(af.inertia) * inertia_scale;
        // Thrust capacity is the nominal airframe's: a heavier drone has less margin.
        let thrust_max = af.thrust_to_weight * af.mass * G * thrust_scale;
        // X configuration. Motor k sits at (sx, sy)·arm/√2 and its drag torque about body z
        // has sign s: 0 front-right, 1 rear-left (s = +1), 2 front-left, 3 rear-right (s = −1).
        let l = af.arm / std::f64::consts::SQRT_2;
        let yaw = af.km / af.kf;
        let pos = [
            (1.0, -1.0, 1.0),
            (-1.0, 1.0, 1.0),
            (1.0, 1.0, -1.0),
            (-1.0, -1.0, -1.0),
        ];
        let mut mix = Matrix4::zeros();
        for (k, (sx, sy, s)) in pos.iter().enumerate() {
            mix[(0, k)] = 1.0;
            mix[(1, k)] = sy * l; // τx = Σ y_k f_k
            mix[(2, k)] = -sx * l; // τy = −Σ x_k f_k
            mix[(3, k)] = s * yaw;
        }
        let unmix = mix
            .try_inverse()
            .expect("X mixer is invertible for arm > 0, km > 0");
        let w = Vector3::new(
            gains.att_bandwidth[0],
            gains.att_bandwidth[1],
            gains.att_bandwidth[2],
        );
        let k_att = inertia.component_mul(&w.component_mul(&w));
        let k_rate = inertia.component_mul(&w) * (2.0 * gains.zeta);
        Self {
            mass,
            inv_mass: 1.0 / mass,
            inertia,
            inv_inertia: inertia.map(|j| 1.0 / j),
            motor_max: thrust_max / 4.0,
            thrust_max,
            tan_tilt: af.tilt_limit_deg.to_radians().tan(),
            drag: Vector3::from(af.drag),
            body_radius: af.body_radius,
            motor_tau,
            mix,
            unmix,
            unmix_arm: 0.25 / l,
            unmix_yaw: 0.25 / yaw,
            k_att,
            k_rate,
            heading_half: [1.0, 0.0],
        }
    }

    /// The same drone holding heading ψ (rad) instead of 0.
    pub fn with_heading(mut self, psi: f64) -> Self {
        let (s, c) = (0.5 * psi).sin_cos();
        self.heading_half = [c, s];
        self
    }

    /// Thrust that balances gravity, N.
    pub fn hover_thrust(&self) -> f64 {
        self.mass * G
    }
}

/// Controller gains as bandwidths (SPEC §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// Position-loop natural frequency ω_p, rad/s: K_p = ω_p², K_v = 2ζω_p.
    pub pos_bandwidth: f64,
    /// Attitude-loop natural frequencies (roll, pitch, yaw), rad/s.
    pub att_bandwidth: [f64; 3],
    /// Damping ratio ζ of both loops.
    pub zeta: f64,
    /// Body-rate gain multiplier for the `thrust_rates` action mode (K = J·this), 1/s.
    pub rate_bandwidth: f64,
}

impl Default for Gains {
    fn default() -> Self {
        Self {
            pos_bandwidth: 2.0,
            att_bandwidth: [20.0, 20.0, 10.0],
            zeta: 0.8,
            rate_bandwidth: 20.0,
        }
    }
}

impl Gains {
    pub fn kp(&self) -> f64 {
        self.pos_bandwidth * self.pos_bandwidth
    }
    pub fn kv(&self) -> f64 {
        2.0 * self.zeta * self.pos_bandwidth
    }
}

/// How actions are interpreted (issue: action modes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    /// The planner's displacement h, normalised to [−1, 1] per axis and scaled by `h_box`;
    /// the reference Y = x + h is held for one planning period τ (eq. 6).
    Displacement,
    /// Collective thrust in [−1, 1] → [0, T_max] and body rates in [−1, 1] → ±`max_rate`.
    ThrustRates,
}

/// Penalty φ of the cost (SPEC §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phi {
    Square,
    Abs,
}

impl Phi {
    #[inline]
    pub fn eval(self, e: f64) -> f64 {
        match self {
            Self::Square => e * e,
            Self::Abs => e.abs(),
        }
    }
}

/// The local cost of eqs. 7, 8, 13 and the displacement bounds of eq. 11.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostParams {
    /// Weight ρ of the target term (paper: 5).
    pub rho: f64,
    /// Gain σ of the repulsion weight a_ij, m (paper: 0.4).
    pub sigma: f64,
    /// Safety distance c of a_ij, m (paper: 0.5).
    pub c: f64,
    /// Neighbourhood radius l of eq. 1, m: the communication range `comm.range`, copied in by
    /// [`Config::planner_config`] so the cost and the observation use one l. Not a setting.
    #[serde(skip, default = "default_range")]
    pub neighbour_range: f64,
    /// Dead-band Λ_min (paper: 0.1).
    pub lambda_min: f64,
    pub phi: Phi,
    /// Keep failed members in the sum as repulsion-only obstacles instead of dropping them.
    pub failed_as_obstacle: bool,
    /// Per-axis displacement bound, m (paper: 0.4).
    pub h_box: f64,
    /// Displacement norm bounds, m (paper: 0.2 and 0.7).
    pub h_min: f64,
    pub h_max: f64,
}

impl Default for CostParams {
    fn default() -> Self {
        Self {
            rho: 5.0,
            sigma: 0.4,
            c: 0.5,
            neighbour_range: 5.0,
            lambda_min: 0.1,
            phi: Phi::Square,
            failed_as_obstacle: false,
            h_box: 0.4,
            h_min: 0.2,
            h_max: 0.7,
        }
    }
}

/// Target motion (SPEC §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TargetMotion {
    /// A static target at `position` (x, y), m.
    Fixed { position: [f64; 2] },
    /// The target jumps between `waypoints` every `interval` seconds.
    Switching {
        waypoints: Vec<[f64; 2]>,
        interval: f64,
    },
    /// Uniform circular motion: centre and radius in m, angular speed in rad/s.
    Circle {
        center: [f64; 2],
        radius: f64,
        angular_speed: f64,
    },
    /// Back and forth between `start` and `end` at `speed` m/s.
    Line {
        start: [f64; 2],
        end: [f64; 2],
        speed: f64,
    },
    /// A smooth random "joystick" walk: the velocity is an Ornstein–Uhlenbeck process with
    /// time constant `tau` s and stationary speed std `speed` m/s, kept within `radius` m of the
    /// origin.
    RandomWalk { speed: f64, tau: f64, radius: f64 },
}

/// External disturbances (SPEC §6, scenario `disturbance`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    /// Steady wind velocity, m/s (acts through the linear drag).
    pub wind: [f64; 3],
    /// Per-episode random wind: each axis of the fleet's wind gets N(0, wind_std²), m/s.
    pub wind_std: f64,
    /// Impulses per second per drone (Poisson); each a velocity kick with N(0, σ²) per
    /// horizontal axis, σ = `impulse_std` m/s.
    pub impulse_rate: f64,
    pub impulse_std: f64,
    /// Gusts per second per drone (Poisson); each a constant horizontal force of random
    /// direction and magnitude m·`gust_accel` (N) held for `gust_duration` s.
    pub gust_rate: f64,
    /// Gust acceleration, m/s² (the force scales with each drone's mass).
    pub gust_accel: f64,
    pub gust_duration: f64,
}

impl Default for Disturbance {
    fn default() -> Self {
        Self {
            wind: [0.0; 3],
            wind_std: 0.0,
            impulse_rate: 0.0,
            impulse_std: 0.0,
            gust_rate: 0.0,
            gust_accel: 0.0,
            gust_duration: 0.0,
        }
    }
}

impl Disturbance {
    pub fn is_active(&self) -> bool {
        self.wind != [0.0; 3]
            || self.wind_std > 0.0
            || self.impulse_rate > 0.0
            || self.gust_rate > 0.0
    }
}

/// One scheduled member failure (SPEC §6, `member_failure`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Failure {
    /// Index of the failing agent.
    pub agent: usize,
    /// Time of failure, s.
    pub time: f64,
}

/// Per-episode domain randomisation: each drone's value is nominal·U[1 − s, 1 + s].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Randomize {
    pub mass: f64,
    pub inertia: f64,
    pub thrust: f64,
}

/// Simulation: time steps, airframe, flight mode (SPEC §2–§3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Simulation {
    /// Airframe name ("ardrone2" or "cf2x").
    pub airframe: String,
    /// Physics integration step, s (RK4).
    pub sim_dt: f64,
    /// Controller period, s; a whole multiple of sim_dt.
    pub ctrl_dt: f64,
    /// Planning period τ, s (one env step); a whole multiple of ctrl_dt.
    pub plan_dt: f64,
    /// Episode length, s (truncation).
    pub episode_time: f64,
    /// Flight altitude, m: start altitude and the held altitude in 2-D planning.
    pub altitude: f64,
    /// Desired heading ψ of every drone's attitude loop, rad (SPEC §3: q_d = q_tilt ⊗ q_z(ψ)).
    pub heading: f64,
    /// 3-D planning (h_z free) instead of the paper's 2-D planning. The planners' `planar`
    /// switch is derived from it.
    pub planning_3d: bool,
    /// Floor clearance of 3-D planning, m [SPEC §4 choice]: every planner only considers
    /// displacements whose position reference is at least this high, and the env holds every
    /// reference at least this high (a learned policy's too). A failing member still descends.
    /// Unused in 2-D planning (the altitude is held). A stored configuration without the field
    /// has the default, which changes nothing in 2-D.
    #[serde(default = "default_min_altitude")]
    pub min_altitude: f64,
    pub action_mode: ActionMode,
    /// Body-rate scale of the `thrust_rates` mode, rad/s.
    pub max_rate: f64,
    /// Motor lag time constant, s (0 = off).
    pub motor_tau: f64,
    /// Arithmetic of the integrate stage (controller + RK4): "f32" (default) or "f64" lanes
    /// (`crate::simd::Precision`). A stored configuration without the field is f64, the only
    /// precision before it existed, so older snapshots and replay files stay exact.
    #[serde(default = "Precision::legacy")]
    pub precision: Precision,
}

impl Default for Simulation {
    fn default() -> Self {
        Self {
            airframe: "ardrone2".into(),
            sim_dt: 0.005,
            ctrl_dt: 0.005,
            plan_dt: 0.1,
            episode_time: 30.0,
            altitude: 1.0,
            heading: 0.0,
            planning_3d: false,
            min_altitude: default_min_altitude(),
            action_mode: ActionMode::Displacement,
            max_rate: 3.0,
            motor_tau: 0.0,
            precision: Precision::default(),
        }
    }
}

/// `sim.min_altitude`'s default, m: half the default flight altitude.
fn default_min_altitude() -> f64 {
    0.5
}

impl Simulation {
    pub fn validate(&self) -> Result<()> {
        Airframe::by_name(&self.airframe)?.validate()?;
        check("sim.sim_dt", self.sim_dt)?;
        check("sim.ctrl_dt", self.ctrl_dt)?;
        check("sim.plan_dt", self.plan_dt)?;
        check("sim.episode_time", self.episode_time)?;
        let t = self.timing()?;
        if t.substeps > MAX_SUBSTEPS {
            return Err(Error::config(format!(
                "sim.plan_dt / sim.sim_dt = {} physics substeps per step must be <= \
                 {MAX_SUBSTEPS} (sim.plan_dt = {}, sim.sim_dt = {}): a step would run for \
                 minutes",
                t.substeps,
                short(self.plan_dt),
                short(self.sim_dt)
            )));
        }
        if t.max_steps > MAX_EPISODE_STEPS {
            return Err(Error::config(format!(
                "sim.episode_time / sim.plan_dt = {} steps per episode must be <= \
                 {MAX_EPISODE_STEPS}",
                t.max_steps
            )));
        }
        check("sim.altitude", self.altitude)?;
        check("sim.min_altitude", self.min_altitude)?;
        check("sim.heading", self.heading)?;
        check("sim.max_rate", self.max_rate)?;
        check("sim.motor_tau", self.motor_tau)?;
        Ok(())
    }

    pub fn timing(&self) -> Result<Timing> {
        check("sim.sim_dt", self.sim_dt)?;
        check("sim.ctrl_dt", self.ctrl_dt)?;
        check("sim.plan_dt", self.plan_dt)?;
        check("sim.episode_time", self.episode_time)?;
        let ctrl_every = whole_ratio("sim.ctrl_dt", self.ctrl_dt, "sim.sim_dt", self.sim_dt)?;
        let plan = whole_ratio("sim.plan_dt", self.plan_dt, "sim.ctrl_dt", self.ctrl_dt)?;
        // Both checked finite and > 0 above; the ratio is at most 1e6 / 1e-5 = 1e11.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let max_steps = (self.episode_time / self.plan_dt).round().max(1.0) as usize;
        Ok(Timing {
            substeps: ctrl_every * plan,
            ctrl_every,
            max_steps,
        })
    }
}

impl Gains {
    pub fn validate(&self) -> Result<()> {
        check("gains.pos_bandwidth", self.pos_bandwidth)?;
        for (k, w) in self.att_bandwidth.iter().enumerate() {
            check(&format!("gains.att_bandwidth[{k}]"), *w)?;
        }
        check("gains.zeta", self.zeta)?;
        check("gains.rate_bandwidth", self.rate_bandwidth)
    }
}

impl CostParams {
    /// The one check of the cost's parameters, shared by the reward, the metrics and every
    /// planner (they all use this one `cost`).
    pub fn validate(&self) -> Result<()> {
        check("cost.rho", self.rho)?;
        check("cost.sigma", self.sigma)?;
        check("cost.c", self.c)?;
        if self.c > MAX_C_OVER_SIGMA * self.sigma {
            return Err(Error::config(format!(
                "cost.c / cost.sigma = {} / {} must be <= {MAX_C_OVER_SIGMA}: the repulsion \
                 weight 1 + exp((c - d)/sigma) of eq. 13 would overflow",
                short(self.c),
                short(self.sigma)
            )));
        }
        check("cost.lambda_min", self.lambda_min)?;
        check("cost.h_box", self.h_box)?;
        check("cost.h_min", self.h_min)?;
        check("cost.h_max", self.h_max)?;
        if self.h_min > self.h_max {
            return Err(Error::config(format!(
                "cost.h_min = {} must be <= cost.h_max = {}",
                short(self.h_min),
                short(self.h_max)
            )));
        }
        Ok(())
    }
}

fn default_range() -> f64 {
    Comm::default().range
}

/// Communication between agents (SPEC §10): whom an agent hears, and how well. It shapes each
/// agent's observation and so what every planner plans with; the metrics use the true state.
/// The default is perfect communication within l = 5 m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Comm {
    /// Range l, m (eq. 1): a neighbour farther away is not heard. Also the cost's l.
    pub range: f64,
    /// Per-link, per-period probability that a neighbour's message is lost.
    pub dropout: f64,
    /// Delay of every message in planning periods: neighbours are seen as they were
    /// `latency` periods ago.
    pub latency: usize,
    /// Std of the noise on the position a neighbour reports, m (per axis).
    pub range_noise: f64,
}

impl Default for Comm {
    fn default() -> Self {
        Self {
            range: 5.0,
            dropout: 0.0,
            latency: 0,
            range_noise: 0.0,
        }
    }
}

/// Longest message delay kept, planning periods: the history ring buffer holds this many
/// past states per fleet.
pub const MAX_LATENCY: usize = 100;

impl Comm {
    /// Whether the model draws random numbers (dropout or range noise).
    pub fn draws(&self) -> bool {
        self.dropout > 0.0 || self.range_noise > 0.0
    }

    pub fn validate(&self) -> Result<()> {
        check("comm.range", self.range)?;
        check("comm.dropout", self.dropout)?;
        check_count("comm.latency", self.latency)?;
        check("comm.range_noise", self.range_noise)
    }
}

/// The default ring radius for `n` agents (SPEC §10): d_p(n) = max(d_p, s/(2·sin(π/n))) with
/// s = d_p, so ring neighbours are never closer than at n = 6 (1.9 m by default) and the ring
/// grows with n from n = 7 (n = 12: 3.67 m; n = 48: 14.5 m).
pub fn swarm_radius(d_p: f64, n: usize) -> f64 {
    let r = d_p / (2.0 * (std::f64::consts::PI / n.max(2) as f64).sin());
    // At n = 6 the two agree up to rounding (sin(π/6) is not exactly ½): keep d_p itself.
    if r <= d_p * (1.0 + 1e-12) {
        d_p
    } else {
        r
    }
}

/// The default settling tolerance `pso.settle` for n > 3 (SPEC §10 [choice], docs/SCALING.md):
/// inside the dead-band a swarm agent keeps descending Λ_i until the best displacement gains
/// less than 3 % of Λ_min. Measured at n = 24 (seeds 0 and 1, 10 runs each): 0.01 settles the
/// ring in 26.8 s on average (E_F 0.035 m, one run of 20 not by 30 s), 0.03 in 20.6 s (E_F
/// 0.053 m), 0.05 in 19.1 s (E_F 0.060 m).
pub const SWARM_SETTLE: f64 = 0.03;

/// `pso.settle` for a fleet of `n`: off for the paper's n ≤ 3 (agents stop on entering the
/// dead-band, SPEC §9), [`SWARM_SETTLE`] for n > 3.
pub fn swarm_settle(n: usize) -> f64 {
    if n > 3 {
        SWARM_SETTLE
    } else {
        0.0
    }
}

/// The default start half width for `n` drones `sep` apart (SPEC §10): 5 m, or √n·sep m when
/// that is too small (one drone per 4 sep² at most, far below the packing limit of rejection
/// sampling).
pub fn start_half_width(n: usize, sep: f64) -> f64 {
    5f64.max((n as f64).sqrt() * sep)
}

/// Default neighbour slots K: min(n − 1, 6), so one policy flies any fleet size (SPEC §10).
pub const DEFAULT_SLOTS: usize = 6;

/// The desired formation (SPEC §4 geometry) and what each agent observes of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    /// Desired distance to the target d_p, m.
    pub target_distance: f64,
    /// Desired pairwise distances d_ij as a flat n×n row-major matrix, m; empty = the regular
    /// n-gon chords of radius d_p.
    pub pair_distances: Vec<f64>,
    /// Neighbour slots K in the observation (nearest first); `None` = min(n − 1, 6).
    pub neighbour_slots: Option<usize>,
}

impl Geometry {
    pub fn validate(&self, n: usize) -> Result<()> {
        check("geometry.target_distance", self.target_distance)?;
        if !self.pair_distances.is_empty() {
            if self.pair_distances.len() != n * n {
                return Err(Error::config(format!(
                    "geometry.pair_distances has {} entries, expected n_agents² = {} \
                     (row-major n×n)",
                    self.pair_distances.len(),
                    n * n
                )));
            }
            for i in 0..n {
                for j in 0..n {
                    let d = self.pair_distances[i * n + j];
                    // The diagonal is never read.
                    if i != j {
                        check(&format!("geometry.pair_distances[{}]", i * n + j), d)?;
                    }
                    if (d - self.pair_distances[j * n + i]).abs() > 1e-9 {
                        return Err(Error::config(format!(
                            "geometry.pair_distances must be symmetric: [{i}][{j}] = {d} but \
                             [{j}][{i}] = {}",
                            self.pair_distances[j * n + i]
                        )));
                    }
                }
            }
        }
        if let Some(k) = self.neighbour_slots {
            check_count("geometry.neighbour_slots", k)?;
        }
        Ok(())
    }
}

/// Start positions (SPEC §6): uniform in a square at the flight altitude.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Starts {
    /// Start positions are uniform in [−half_width, half_width]², m...
    pub half_width: f64,
    /// ... with at least this distance between drones, m.
    pub min_separation: f64,
    /// Random initial yaw in [−π, π) instead of 0.
    pub random_yaw: bool,
}

impl Default for Starts {
    fn default() -> Self {
        Self {
            half_width: 5.0,
            min_separation: 1.0,
            random_yaw: false,
        }
    }
}

impl Starts {
    pub fn validate(&self, n: usize) -> Result<()> {
        check("start.half_width", self.half_width)?;
        check("start.min_separation", self.min_separation)?;
        // Rejection sampling needs room: n discs of radius sep/2 in the square, generously.
        let side = 2.0 * self.half_width + self.min_separation;
        let needed = n as f64 * self.min_separation.powi(2);
        if needed > 0.5 * side * side {
            return Err(Error::config(format!(
                "{n} drones {} m apart do not fit in the start square of half width {} m \
                 (start.min_separation, start.half_width)",
                short(self.min_separation),
                short(self.half_width)
            )));
        }
        Ok(())
    }
}

impl TargetMotion {
    /// The farthest the target gets from the origin, m (horizontal).
    pub fn extent(&self) -> f64 {
        let r = |p: &[f64; 2]| p[0].hypot(p[1]);
        match self {
            Self::Fixed { position } => r(position),
            Self::Switching { waypoints, .. } => waypoints.iter().map(r).fold(0.0, f64::max),
            Self::Circle { center, radius, .. } => r(center) + radius,
            Self::Line { start, end, .. } => r(start).max(r(end)),
            Self::RandomWalk { radius, .. } => *radius,
        }
    }

    pub fn validate(&self) -> Result<()> {
        match self {
            Self::Fixed { position } => check2("target.position", position),
            Self::Switching {
                waypoints,
                interval,
            } => {
                if waypoints.is_empty() {
                    return Err(Error::config("target.waypoints must not be empty"));
                }
                check_count("target.waypoints", waypoints.len())?;
                for (k, w) in waypoints.iter().enumerate() {
                    check2(&format!("target.waypoints[{k}]"), w)?;
                }
                check("target.interval", *interval)
            }
            Self::Circle {
                center,
                radius,
                angular_speed,
            } => {
                check2("target.center", center)?;
                check("target.radius", *radius)?;
                check("target.angular_speed", *angular_speed)
            }
            Self::Line { start, end, speed } => {
                check2("target.start", start)?;
                check2("target.end", end)?;
                check("target.speed", *speed)
            }
            Self::RandomWalk { speed, tau, radius } => {
                check("target.speed", *speed)?;
                check("target.tau", *tau)?;
                check("target.radius", *radius)?;
                if *radius <= 0.0 {
                    return Err(Error::config(
                        "target.radius = 0 must be > 0 for a random walk",
                    ));
                }
                Ok(())
            }
        }
    }
}

impl Disturbance {
    pub fn validate(&self) -> Result<()> {
        for (k, w) in self.wind.iter().enumerate() {
            check(&format!("disturbance.wind[{k}]"), *w)?;
        }
        check("disturbance.wind_std", self.wind_std)?;
        check("disturbance.impulse_rate", self.impulse_rate)?;
        check("disturbance.impulse_std", self.impulse_std)?;
        check("disturbance.gust_rate", self.gust_rate)?;
        check("disturbance.gust_accel", self.gust_accel)?;
        check("disturbance.gust_duration", self.gust_duration)
    }
}

impl Failure {
    pub fn validate(&self, k: usize, n: usize) -> Result<()> {
        if self.agent >= n {
            return Err(Error::config(format!(
                "failures[{k}].agent = {} does not exist (n_agents = {n})",
                self.agent
            )));
        }
        check(&format!("failures[{k}].time"), self.time)
    }
}

impl Randomize {
    pub fn validate(&self) -> Result<()> {
        check("randomize.mass", self.mass)?;
        check("randomize.inertia", self.inertia)?;
        check("randomize.thrust", self.thrust)
    }
}

/// The reward (SPEC §7 and the training terms): −scale·Λ_i(0) − effort and speed terms −
/// penalties.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reward {
    /// Weight of −Λ_i(0).
    pub scale: f64,
    /// Per-step cost of the action's Euclidean norm (normalised action units, after clipping
    /// to [−1, 1]); 0 = the paper's cost only.
    pub action_penalty: f64,
    /// Per-step cost of the agent's speed, per m/s; 0 = off.
    pub speed_penalty: f64,
    /// Per step in collision.
    pub collision_penalty: f64,
    /// Once, on crashing.
    pub crash_penalty: f64,
}

impl Default for Reward {
    fn default() -> Self {
        Self {
            scale: 0.1,
            action_penalty: 0.0,
            speed_penalty: 0.0,
            collision_penalty: 10.0,
            crash_penalty: 10.0,
        }
    }
}

impl Reward {
    pub fn validate(&self) -> Result<()> {
        check("reward.scale", self.scale)?;
        check("reward.action_penalty", self.action_penalty)?;
        check("reward.speed_penalty", self.speed_penalty)?;
        check("reward.collision_penalty", self.collision_penalty)?;
        check("reward.crash_penalty", self.crash_penalty)
    }
}

/// When a drone's flight ends: crashes, the arena, landing (SPEC §2, §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Termination {
    /// Tilt beyond which a drone has crashed, degrees.
    pub crash_tilt_deg: f64,
    /// Half width of the square arena, m; leaving it (or rising above `ceiling`) is a crash.
    pub arena_half_width: f64,
    pub ceiling: f64,
    /// A drone touching the floor slower than this has landed; faster, it crashed, m/s.
    pub landing_speed: f64,
    /// Descent speed of a failed member while it lands, m/s.
    pub failure_descent_speed: f64,
}

impl Default for Termination {
    fn default() -> Self {
        Self {
            crash_tilt_deg: 75.0,
            arena_half_width: 20.0,
            ceiling: 10.0,
            landing_speed: 1.0,
            failure_descent_speed: 0.4,
        }
    }
}

impl Termination {
    pub fn validate(&self, altitude: f64, min_altitude: f64) -> Result<()> {
        check("termination.crash_tilt_deg", self.crash_tilt_deg)?;
        check("termination.arena_half_width", self.arena_half_width)?;
        check("termination.ceiling", self.ceiling)?;
        if self.ceiling <= altitude {
            return Err(Error::config(format!(
                "termination.ceiling = {} must be above sim.altitude = {}",
                short(self.ceiling),
                short(altitude)
            )));
        }
        if self.ceiling <= min_altitude {
            return Err(Error::config(format!(
                "termination.ceiling = {} must be above sim.min_altitude = {} (the floor \
                 clearance of 3-D planning)",
                short(self.ceiling),
                short(min_altitude)
            )));
        }
        check("termination.landing_speed", self.landing_speed)?;
        check(
            "termination.failure_descent_speed",
            self.failure_descent_speed,
        )
    }
}

/// The full configuration of one fleet (all fleets of a batch share it), in sections that each
/// validate themselves. The planners' parameters are sections too, so one `cost` serves the
/// reward, the metrics and every planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Number of drones per fleet, ≥ 1.
    pub n_agents: usize,
    pub sim: Simulation,
    pub gains: Gains,
    pub cost: CostParams,
    pub geometry: Geometry,
    pub start: Starts,
    pub target: TargetMotion,
    pub disturbance: Disturbance,
    pub failures: Vec<Failure>,
    pub randomize: Randomize,
    pub reward: Reward,
    pub termination: Termination,
    pub comm: Comm,
    pub pso: PsoParams,
    pub apf: ApfParams,
    pub mpc: MpcParams,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            n_agents: 3,
            sim: Simulation::default(),
            gains: Gains::default(),
            cost: CostParams::default(),
            geometry: Geometry {
                target_distance: 1.9,
                pair_distances: Vec::new(),
                neighbour_slots: None,
            },
            start: Starts::default(),
            target: TargetMotion::Fixed {
                position: [0.0, 0.0],
            },
            disturbance: Disturbance::default(),
            failures: Vec::new(),
            randomize: Randomize::default(),
            reward: Reward::default(),
            termination: Termination::default(),
            comm: Comm::default(),
            pso: PsoParams::default(),
            apf: ApfParams::default(),
            mpc: MpcParams::default(),
        }
    }
}

/// Field names of the flat configuration before it had sections, and where each lives now:
/// `FleetBatch(sim_dt=0.01)` still means `sim={"sim_dt": 0.01}`.
pub const LEGACY_KEYS: [(&str, &str, &str); 26] = [
    ("airframe", "sim", "airframe"),
    ("sim_dt", "sim", "sim_dt"),
    ("ctrl_dt", "sim", "ctrl_dt"),
    ("plan_dt", "sim", "plan_dt"),
    ("episode_time", "sim", "episode_time"),
    ("altitude", "sim", "altitude"),
    ("planning_3d", "sim", "planning_3d"),
    ("action_mode", "sim", "action_mode"),
    ("max_rate", "sim", "max_rate"),
    ("motor_tau", "sim", "motor_tau"),
    ("target_distance", "geometry", "target_distance"),
    ("pair_distances", "geometry", "pair_distances"),
    ("neighbour_slots", "geometry", "neighbour_slots"),
    ("start_half_width", "start", "half_width"),
    ("start_min_separation", "start", "min_separation"),
    ("random_yaw", "start", "random_yaw"),
    ("reward_scale", "reward", "scale"),
    ("action_penalty", "reward", "action_penalty"),
    ("speed_penalty", "reward", "speed_penalty"),
    ("collision_penalty", "reward", "collision_penalty"),
    ("crash_penalty", "reward", "crash_penalty"),
    ("crash_tilt_deg", "termination", "crash_tilt_deg"),
    ("arena_half_width", "termination", "arena_half_width"),
    ("ceiling", "termination", "ceiling"),
    ("landing_speed", "termination", "landing_speed"),
    (
        "failure_descent_speed",
        "termination",
        "failure_descent_speed",
    ),
];

fn positive(name: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(Error::config(format!(
            "{name} = {} must be a finite number > 0",
            short(v)
        )))
    }
}

fn non_negative(name: &str, v: f64) -> Result<()> {
    if v >= 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(Error::config(format!(
            "{name} = {} must be a finite number >= 0",
            short(v)
        )))
    }
}

fn in_range(name: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(Error::config(format!(
            "{name} = {} must be in [{lo}, {hi}]",
            short(v)
        )))
    }
}

/// `total / step` as a whole number, or an error naming both.
fn whole_ratio(total_name: &str, total: f64, step_name: &str, step: f64) -> Result<usize> {
    let r = total / step;
    let k = r.round();
    // Bounded before the cast: a ratio beyond usize would wrap (1e-300 s steps once gave
    // 18446744073709551596 substeps).
    if !(1.0..=1e9).contains(&k) || (r - k).abs() > 1e-6 * k {
        return Err(Error::config(format!(
            "{total_name} = {} must be a whole multiple (>= 1) of {step_name} = {}",
            short(total),
            short(step)
        )));
    }
    // In 1..=1e9, checked above.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    Ok(k as usize)
}

/// Derived, validated timing.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    /// Physics substeps per env step.
    pub substeps: usize,
    /// Physics substeps per controller update.
    pub ctrl_every: usize,
    /// Env steps per episode.
    pub max_steps: usize,
}

impl Config {
    /// Check every section, then what spans sections; the error names the field path, its
    /// value and what is allowed.
    pub fn validate(&self) -> Result<()> {
        let n = self.n_agents;
        check_count("n_agents", n)?;
        check_count("failures", self.failures.len())?;
        self.sim.validate()?;
        self.gains.validate()?;
        self.cost.validate()?;
        if self.cost.h_min > self.cost.h_box * std::f64::consts::SQRT_2 && !self.sim.planning_3d {
            return Err(Error::config(format!(
                "cost.h_min = {} is unreachable inside the ±{} m box (cost.h_box) in 2-D planning",
                short(self.cost.h_min),
                short(self.cost.h_box)
            )));
        }
        self.geometry.validate(n)?;
        self.start.validate(n)?;
        self.target.validate()?;
        self.disturbance.validate()?;
        for (k, f) in self.failures.iter().enumerate() {
            f.validate(k, n)?;
        }
        self.randomize.validate()?;
        self.validate_hover()?;
        self.reward.validate()?;
        self.termination
            .validate(self.sim.altitude, self.sim.min_altitude)?;
        self.comm.validate()?;
        self.validate_geometry()?;
        self.pso.validate()?;
        self.apf.validate()?;
        self.mpc.validate()?;
        Ok(())
    }

    pub fn timing(&self) -> Result<Timing> {
        self.sim.timing()
    }

    /// Every drone the randomisation can draw must be able to hover: the weakest thrust
    /// T_max·(1 − randomize.thrust) over the heaviest weight m·g·(1 + randomize.mass) above 1,
    /// the rule `airframe.thrust_to_weight` > 1 applies to the nominal drone. Each spread alone
    /// is bounded (docs/LIMITS.md), but together they reached a thrust/weight of 0.8 (ardrone2,
    /// 0.5 and 0.4): about 2 % of the drones then sank to the floor from the first step.
    fn validate_hover(&self) -> Result<()> {
        let af = Airframe::by_name(&self.sim.airframe)?;
        let r = &self.randomize;
        let worst = af.thrust_to_weight * (1.0 - r.thrust) / (1.0 + r.mass);
        if worst <= 1.0 {
            return Err(Error::config(format!(
                "randomize.mass = {} with randomize.thrust = {} can draw a drone of {} with \
                 thrust/weight {worst:.3} (airframe thrust_to_weight {} · (1 − thrust) / \
                 (1 + mass)), which cannot hover: it must stay > 1",
                short(r.mass),
                short(r.thrust),
                self.sim.airframe,
                af.thrust_to_weight
            )));
        }
        Ok(())
    }

    /// What can be flown at all (SPEC §10): ring neighbours farther apart than two bodies, and
    /// the ring, the starts and the target's path inside the arena.
    fn validate_geometry(&self) -> Result<()> {
        let n = self.n_agents;
        let af = Airframe::by_name(&self.sim.airframe)?;
        let body = 2.0 * af.body_radius;
        if n >= 2 {
            let d = self.desired_pairs();
            let (mut closest, mut pair) = (f64::INFINITY, (0, 1));
            for i in 0..n {
                for j in (i + 1)..n {
                    if d[i * n + j] < closest {
                        closest = d[i * n + j];
                        pair = (i, j);
                    }
                }
            }
            if closest <= body {
                return Err(Error::config(format!(
                    "agents {} and {} would hold {closest:.3} m apart, within two body radii \
                     ({body} m): raise geometry.target_distance (ring radius for n = {n}) or \
                     set geometry.pair_distances",
                    pair.0, pair.1
                )));
            }
        }
        if self.comm.range <= body {
            return Err(Error::config(format!(
                "comm.range = {} m must exceed two body radii ({body} m): drones must hear a \
                 neighbour before they touch it",
                self.comm.range
            )));
        }
        let reach = self.target.extent() + self.geometry.target_distance;
        let arena = self.termination.arena_half_width;
        if reach >= arena {
            return Err(Error::config(format!(
                "the ring (radius geometry.target_distance = {}) around the target's path (up \
                 to {:.3} m from the origin) leaves the arena of half width \
                 termination.arena_half_width = {arena}",
                self.geometry.target_distance,
                self.target.extent()
            )));
        }
        if self.start.half_width >= arena {
            return Err(Error::config(format!(
                "the start square (start.half_width = {}) leaves the arena \
                 (termination.arena_half_width = {arena})",
                self.start.half_width
            )));
        }
        Ok(())
    }

    /// 2-D planning (the paper's), derived from `sim.planning_3d`.
    pub fn planar(&self) -> bool {
        !self.sim.planning_3d
    }

    /// What the planners need: the one `cost`, the planning dimension and period, their own
    /// sections, and the position loop's gains (the MPC plans that loop's references).
    pub fn planner_config(&self) -> PlannerConfig {
        PlannerConfig {
            cost: CostParams {
                neighbour_range: self.comm.range,
                ..self.cost.clone()
            },
            planar: self.planar(),
            plan_dt: self.sim.plan_dt,
            pso: self.pso.clone(),
            apf: self.apf.clone(),
            mpc: self.mpc.clone(),
            loop_gains: [self.gains.kp(), self.gains.kv()],
            floor: Some(Floor {
                min_altitude: self.sim.min_altitude,
                target_altitude: self.sim.altitude,
            }),
        }
    }

    pub fn slots(&self) -> usize {
        self.geometry
            .neighbour_slots
            .unwrap_or(self.n_agents.saturating_sub(1).min(DEFAULT_SLOTS))
    }

    /// Action dimension of the configured mode.
    pub fn action_dim(&self) -> usize {
        match self.sim.action_mode {
            ActionMode::Displacement if self.sim.planning_3d => 3,
            ActionMode::Displacement => 2,
            ActionMode::ThrustRates => 4,
        }
    }

    /// The desired distance matrix d_ij, flat n×n (SPEC §4 geometry): the user's, or the chords
    /// 2·d_p·sin(π·k/n) of the regular n-gon of radius d_p between agents k places apart.
    pub fn desired_pairs(&self) -> Vec<f64> {
        let n = self.n_agents;
        if !self.geometry.pair_distances.is_empty() {
            return self.geometry.pair_distances.clone();
        }
        // One chord per index gap k (the same expression as before, evaluated n times instead
        // of n² times: a fleet of 1024 would otherwise spend 10⁶ sines on construction).
        let chord: Vec<f64> = (0..n)
            .map(|k| {
                2.0 * self.geometry.target_distance
                    * (std::f64::consts::PI * k as f64 / n as f64).sin()
            })
            .collect();
        let mut d = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                if i != j {
                    d[i * n + j] = chord[i.abs_diff(j).min(n - i.abs_diff(j))];
                }
            }
        }
        d
    }

    /// Warnings for requests that run but cannot be satisfied (SPEC §4: "warn when the
    /// requested distances are geometrically inconsistent").
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        let n = self.n_agents;
        let d = self.desired_pairs();
        let dp = self.geometry.target_distance;
        for i in 0..n {
            for j in (i + 1)..n {
                let dij = d[i * n + j];
                // Two points on a circle of radius d_p are at most 2·d_p apart.
                if dij > 2.0 * dp + 1e-9 {
                    w.push(format!(
                        "d_{i}{j} = {dij} exceeds the ring's diameter 2·d_p = {}: unreachable",
                        2.0 * dp
                    ));
                }
            }
        }
        // With index chords only ring neighbours (k = 1) must hear each other; farther pairs
        // beyond range l are the normal case in a swarm.
        if n >= 2 {
            let ring = d[1];
            if ring >= self.comm.range {
                w.push(format!(
                    "ring neighbours are {ring:.3} m apart, beyond comm.range = {}: no pair term \
                     ever acts, the fleet cannot keep its spacing",
                    self.comm.range
                ));
            }
        }
        if n == 3 && !self.geometry.pair_distances.is_empty() {
            // The triangle inequality on the ring: the three chords must close around the
            // target; the paper's printed 1.732 / 2.464 pair settles on an arc instead.
            let a = d[1];
            let b = d[2];
            let c = d[n + 2];
            let s = (a + b + c) / 2.0;
            let area2 = s * (s - a) * (s - b) * (s - c);
            if area2 > 0.0 {
                let circum = a * b * c / (4.0 * area2.sqrt());
                if (circum - dp).abs() > 0.05 * dp {
                    w.push(format!(
                        "the pair distances form a triangle with circumradius {circum:.3} m, not \
                         d_p = {dp}: the fleet cannot satisfy both"
                    ));
                }
            }
        }
        w
    }
}

fn check2(name: &str, v: &[f64; 2]) -> Result<()> {
    for (k, x) in v.iter().enumerate() {
        check(&format!("{name}[{k}]"), *x)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn randomisation_that_cannot_hover_is_refused() {
        // Each spread inside its own range, but together: ardrone2 at 2·0.6/1.5 = 0.8.
        let mut c = Config::default();
        c.randomize.mass = 0.5;
        c.randomize.thrust = 0.4;
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("randomize.mass") && e.contains("cannot hover"),
            "{e}"
        );
        // cf2x (thrust/weight 2.25) at 0.5 and 0.3: 2.25·0.7/1.5 = 1.05, flies.
        c.sim.airframe = "cf2x".into();
        c.randomize.thrust = 0.3;
        c.validate().unwrap();
        // ardrone2 at the same spreads: 2·0.7/1.5 = 0.93, refused.
        c.sim.airframe = "ardrone2".into();
        assert!(c.validate().is_err());
        c.randomize.mass = 0.3;
        c.validate().unwrap();
    }

    #[test]
    fn a_stored_config_without_a_precision_is_the_f64_kernels() {
        assert_eq!(Config::default().sim.precision, Precision::F32);
        let mut v = serde_json::to_value(Config::default()).unwrap();
        let sim = v["sim"].as_object_mut().unwrap();
        assert_eq!(sim.remove("precision"), Some(serde_json::json!("f32")));
        let old: Config = serde_json::from_value(v).unwrap();
        assert_eq!(old.sim.precision, Precision::F64);
    }
}
