//! A fleet's state as a value (SPEC §1): everything that decides its future and nothing else —
//! the drones, what they were commanded, the scenario's running parts, the clock and the
//! positions of every random stream. Outputs and scratch live elsewhere (`batch`), so a state
//! can be saved, restored, cloned into another fleet or sent to a file and the continuation is
//! bit-identical.

use nalgebra::{Vector3, Vector4};
use serde::{Deserialize, Serialize};

use crate::dynamics::RigidState;
use crate::params::{Airframe, Config, DroneParams};
use crate::rng::{self, Rng, Stream};
use crate::scenario::disturbance::Gust;
use crate::scenario::target::TargetState;

/// An agent's life cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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

impl Status {
    /// In the air: integrated, disturbed, and a physical body for the others.
    pub fn flying(self) -> bool {
        matches!(self, Self::Active | Self::Failing)
    }
}

/// The physical drones, one entry per agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Drones {
    pub rigid: Vec<RigidState>,
    /// Actual motor thrusts, N.
    pub motors: Vec<Vector4<f64>>,
    /// This episode's domain-randomisation factors (mass, inertia, thrust); the drones'
    /// [`DroneParams`] are derived from them.
    pub scales: Vec<[f64; 3]>,
    pub status: Vec<Status>,
}

impl Drones {
    /// Each drone's parameters for this episode, into `out` (a pure function of the config
    /// and `scales`, so a restored state needs no more).
    pub fn params_into(&self, cfg: &Config, af: &Airframe, out: &mut Vec<DroneParams>) {
        out.clear();
        out.extend(self.scales.iter().map(|&[m, j, t]| {
            DroneParams::new(af, &cfg.gains, cfg.sim.motor_tau, m, j, t)
                .with_heading(cfg.sim.heading)
        }));
    }
}

/// What each agent was last commanded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Commands {
    /// Held position reference Y_i (eq. 6), m.
    pub reference: Vec<Vector3<f64>>,
    /// Last displacement command h_i, m.
    pub last_h: Vec<Vector3<f64>>,
    /// ‖a_i‖₂ of the last (clipped, normalised) action, for the reward's effort term.
    pub action_norm: Vec<f64>,
    /// `thrust_rates` mode: collective thrust (N) and body rates (rad/s).
    pub rate_cmd: Vec<(f64, Vector3<f64>)>,
}

/// The scenario's running parts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub target: TargetState,
    /// This episode's steady wind, m/s.
    pub wind: Vector3<f64>,
    /// Each drone's active gust.
    pub gusts: Vec<Gust>,
}

/// The episode clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Clock {
    pub step_count: usize,
    /// Simulated time since the episode started, s.
    pub time: f64,
    /// The episode ended on the last step (in next-step mode it awaits its reset).
    pub done: bool,
}

/// Every random stream of one fleet, at its current position (SPEC §5 seeding).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Streams {
    /// Starts, randomised parameters, wind, target walk.
    pub scenario: Rng,
    /// One per agent: impulses and gusts.
    pub disturbance: Vec<Rng>,
    /// One per agent: the planner's (PSO particles).
    pub planner: Vec<Rng>,
    /// Key of the communication model's counter-based draws (dropout, noise) in this episode:
    /// a draw is a hash of (key, step, receiver, sender), so it needs no stream position and no
    /// draw depends on how many neighbours another agent has. Fresh streams hold the key of
    /// (seed, fleet); every later episode start moves it on ([`rng::next_episode`]).
    pub comm: u64,
}

impl Streams {
    /// Fleet `fleet`'s streams under `seed` (keyed, so independent of threads and batch size).
    pub fn new(seed: u64, fleet: u64, n: usize) -> Self {
        let n = n as u64;
        Self {
            scenario: rng::stream(seed, fleet, rng::FLEET, Stream::Scenario),
            disturbance: (0..n)
                .map(|i| rng::stream(seed, fleet, i, Stream::Disturbance))
                .collect(),
            planner: (0..n)
                .map(|i| rng::stream(seed, fleet, i, Stream::Planner))
                .collect(),
            comm: rng::key(seed, fleet, rng::FLEET, Stream::Comm),
        }
    }
}

/// What an agent broadcasts: its position, velocity and whether it is active (δ).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Broadcast {
    pub p: Vec<Vector3<f64>>,
    pub v: Vec<Vector3<f64>>,
    pub active: Vec<bool>,
}

impl Broadcast {
    pub fn of(drones: &Drones) -> Self {
        Self {
            p: drones.rigid.iter().map(|r| r.p).collect(),
            v: drones.rigid.iter().map(|r| r.v).collect(),
            active: drones.status.iter().map(|s| *s == Status::Active).collect(),
        }
    }
}

/// One fleet's whole state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetState {
    pub clock: Clock,
    pub drones: Drones,
    pub cmd: Commands,
    pub world: World,
    pub rng: Streams,
    /// The last `comm.latency + 1` broadcasts, oldest first (empty without latency): agents
    /// hear the oldest (SPEC §10).
    pub heard: std::collections::VecDeque<Broadcast>,
}

impl FleetState {
    /// A fleet of `n` drones at rest at the origin with fresh streams; `stages::reset_episode`
    /// then starts its first episode.
    pub fn new(n: usize, seed: u64, fleet: u64) -> Self {
        Self {
            clock: Clock {
                step_count: 0,
                time: 0.0,
                done: false,
            },
            drones: Drones {
                rigid: vec![RigidState::at_rest(Vector3::zeros(), 0.0); n],
                motors: vec![Vector4::zeros(); n],
                scales: vec![[1.0; 3]; n],
                status: vec![Status::Active; n],
            },
            cmd: Commands {
                reference: vec![Vector3::zeros(); n],
                last_h: vec![Vector3::zeros(); n],
                action_norm: vec![0.0; n],
                rate_cmd: vec![(0.0, Vector3::zeros()); n],
            },
            world: World {
                target: TargetState {
                    position: Vector3::zeros(),
                    velocity: Vector3::zeros(),
                    leg: 0,
                },
                wind: Vector3::zeros(),
                gusts: vec![Gust::default(); n],
            },
            rng: Streams::new(seed, fleet, n),
            heard: std::collections::VecDeque::new(),
        }
    }

    pub fn n(&self) -> usize {
        self.drones.rigid.len()
    }

    /// The first value of this state that no simulation produces, named for the error
    /// message: a non-finite number anywhere, an attitude off the unit sphere, a
    /// randomisation factor ≤ 0, a gust with negative time left, or a clock that is not
    /// `step_count · plan_dt` within the episode. `None` for every state a step can leave
    /// (the integrator quarantines a drone whose state overflowed, so even a crashed drone's
    /// values are finite). A restore checks this so that edited or corrupted bytes are refused
    /// before they reach an observation.
    pub fn implausible(&self, plan_dt: f64, max_steps: usize) -> Option<String> {
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let c = &self.clock;
        #[allow(clippy::cast_precision_loss)]
        let t = c.step_count as f64 * plan_dt;
        if c.step_count > max_steps || c.time.to_bits() != t.to_bits() {
            return Some(format!(
                "clock: time {} s at step {} (expected step · plan_dt within {max_steps} steps)",
                c.time, c.step_count
            ));
        }
        let d = &self.drones;
        for (i, r) in d.rigid.iter().enumerate() {
            let q = [r.q.w, r.q.i, r.q.j, r.q.k];
            let unit = (q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() <= 1e-6;
            if !finite(r.p.as_slice()) || !finite(r.v.as_slice()) || !finite(r.w.as_slice()) {
                return Some(format!(
                    "drone {i}: a non-finite position, velocity or body rate"
                ));
            }
            if !finite(&q) || !unit {
                return Some(format!("drone {i}: its attitude is not a unit quaternion"));
            }
            if !finite(d.motors[i].as_slice()) {
                return Some(format!("drone {i}: a non-finite motor thrust"));
            }
            if !d.scales[i].iter().all(|x| x.is_finite() && *x > 0.0) {
                return Some(format!("drone {i}: a randomisation factor that is not > 0"));
            }
            let cmd = &self.cmd;
            let (thrust, rates) = cmd.rate_cmd[i];
            if !finite(cmd.reference[i].as_slice())
                || !finite(cmd.last_h[i].as_slice())
                || !cmd.action_norm[i].is_finite()
                || !thrust.is_finite()
                || !finite(rates.as_slice())
            {
                return Some(format!("drone {i}: a non-finite command"));
            }
            let g = &self.world.gusts[i];
            if !(finite(g.accel.as_slice()) && g.remaining.is_finite() && g.remaining >= 0.0) {
                return Some(format!("drone {i}: a gust that is not finite"));
            }
        }
        let w = &self.world;
        if !finite(w.target.position.as_slice())
            || !finite(w.target.velocity.as_slice())
            || !finite(w.wind.as_slice())
        {
            return Some("world: a non-finite target or wind".into());
        }
        let heard = self.heard.iter().flat_map(|b| b.p.iter().chain(&b.v));
        if !heard.into_iter().all(|v| finite(v.as_slice())) {
            return Some("the broadcasts held for latency: a non-finite position".into());
        }
        None
    }
}
