//! Planners that act from one agent's local observation (SPEC §4, §5, §8): the paper's PSO,
//! and the APF and distributed-MPC baselines. All three decode the same observation into a
//! [`LocalView`] and return the same displacement h, so they are interchangeable with each
//! other and with a learned policy.

pub mod apf;
pub mod cost;
pub mod mpc;
pub mod pso;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::observe::ObsLayout;
use crate::params::CostParams;
use crate::rng::Rng;

/// A neighbour as agent i sees it (one valid observation slot).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// x_j − x_i, m (world frame).
    pub rel_pos: Vector3<f64>,
    /// v_j − v_i, m/s.
    pub rel_vel: Vector3<f64>,
    /// Desired distance d_ij, m.
    pub desired: f64,
    /// δ_j: false for a failed or crashed member.
    pub alive: bool,
}

/// What one agent knows when it plans: its own observation, decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalView {
    /// P_d − x_i, m.
    pub to_target: Vector3<f64>,
    /// v_i, m/s.
    pub velocity: Vector3<f64>,
    /// Target velocity, m/s.
    pub target_velocity: Vector3<f64>,
    /// Desired target distance d_p, m.
    pub target_distance: f64,
    /// The previous displacement command h, m (warm start).
    pub last_h: Vector3<f64>,
    /// The neighbours within range l (the valid slots), nearest first.
    pub neighbours: Vec<Neighbour>,
}

impl LocalView {
    /// Decode one agent's observation row.
    pub fn from_obs(obs: &[f32], layout: &ObsLayout) -> Self {
        let v3 = |o: usize| {
            Vector3::new(
                f64::from(obs[o]),
                f64::from(obs[o + 1]),
                f64::from(obs[o + 2]),
            )
        };
        let mut neighbours = Vec::with_capacity(layout.slots);
        for k in 0..layout.slots {
            let o = layout.slot_offset(k);
            if obs[o + ObsLayout::SLOT_VALID] > 0.5 {
                neighbours.push(Neighbour {
                    rel_pos: v3(o + ObsLayout::SLOT_REL_POS),
                    rel_vel: v3(o + ObsLayout::SLOT_REL_VEL),
                    desired: f64::from(obs[o + ObsLayout::SLOT_DESIRED]),
                    alive: obs[o + ObsLayout::SLOT_ALIVE] > 0.5,
                });
            }
        }
        Self {
            to_target: v3(ObsLayout::TARGET_OFFSET),
            velocity: v3(ObsLayout::VELOCITY),
            target_velocity: v3(ObsLayout::TARGET_VELOCITY),
            target_distance: f64::from(obs[ObsLayout::TARGET_DISTANCE]),
            last_h: v3(ObsLayout::LAST_H),
            neighbours,
        }
    }
}

/// Which planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlannerKind {
    Pso,
    Apf,
    Mpc,
}

impl PlannerKind {
    pub const NAMES: [&'static str; 3] = ["pso", "apf", "mpc"];

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "pso" => Ok(Self::Pso),
            "apf" => Ok(Self::Apf),
            "mpc" => Ok(Self::Mpc),
            _ => Err(Error::config(format!(
                "unknown expert {name:?}; valid experts are: {}",
                Self::NAMES.join(", ")
            ))),
        }
    }
}

/// Everything a planner needs besides the observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    pub cost: CostParams,
    /// 2-D planning (h_z = 0, horizontal distances) as in the paper; false = 3-D.
    pub planar: bool,
    /// Planning period τ, s.
    pub plan_dt: f64,
    pub pso: pso::PsoParams,
    pub apf: apf::ApfParams,
    pub mpc: mpc::MpcParams,
    /// The position loop's (K_p, K_v) from `gains` (SPEC §3): the MPC plans that loop's
    /// references, so it must model the same loop.
    pub loop_gains: [f64; 2],
    /// 3-D planning's floor clearance [SPEC §4 choice] from `sim.min_altitude`; ignored in
    /// planar planning. `None` (a planner configuration written without it): no clearance.
    #[serde(default)]
    pub floor: Option<Floor>,
}

/// The floor clearance of 3-D planning [SPEC §4 choice]: every planner only considers
/// displacements whose reference altitude x_i,z + h_z is at least `min_altitude`. The
/// observation holds no absolute position; the target flies at the flight altitude, so an agent
/// reads its own altitude as `target_altitude` − (P_d − x_i)_z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Floor {
    /// The lowest position reference altitude, m (`sim.min_altitude`).
    pub min_altitude: f64,
    /// The target's altitude, m (`sim.altitude`).
    pub target_altitude: f64,
}

impl Floor {
    pub fn validate(&self) -> Result<()> {
        crate::limits::check("sim.min_altitude", self.min_altitude)?;
        crate::limits::check("sim.altitude", self.target_altitude)
    }
}

/// The lowest h_z the floor clearance allows an agent with `view`: [`cost::NO_FLOOR`] in
/// planar planning or without a floor.
pub fn lowest_h_z(floor: Option<&Floor>, planar: bool, view: &LocalView) -> f64 {
    match floor {
        Some(f) if !planar => f.min_altitude - f.target_altitude + view.to_target.z,
        _ => cost::NO_FLOOR,
    }
}

impl PlannerConfig {
    /// Check what every planner shares: the cost and the floor clearance.
    pub fn validate_shared(&self) -> Result<()> {
        self.cost.validate()?;
        if let Some(f) = &self.floor {
            f.validate()?;
        }
        Ok(())
    }
}

/// A planner: one agent's view in, displacement h (m) out. `rng` is the agent's own seeded
/// planner stream (only the stochastic PSO draws from it).
pub trait Planner: Send + Sync {
    fn plan(&self, view: &LocalView, rng: &mut Rng) -> Vector3<f64>;
}

/// Build a planner, validating its parameters.
pub fn build(kind: PlannerKind, cfg: &PlannerConfig) -> Result<Box<dyn Planner>> {
    match kind {
        PlannerKind::Pso => Ok(Box::new(pso::Pso::new(cfg)?)),
        PlannerKind::Apf => Ok(Box::new(apf::Apf::new(cfg)?)),
        PlannerKind::Mpc => Ok(Box::new(mpc::Mpc::new(cfg)?)),
    }
}

/// The normalised action of a displacement h, the first `out.len()` components (2 in planar
/// planning): h_x / h_box and h_y / h_box, and in 3-D h_z / h_max (SPEC §4 [choice]: h_z is
/// bounded by the norm cap only), each clipped to [−1, 1]. The env maps it back
/// (`stages::act`), so a planner's bounded h round-trips.
pub fn action_of(h: &Vector3<f64>, h_box: f64, h_max: f64, out: &mut [f32]) {
    for (k, a) in out.iter_mut().enumerate() {
        let x = h[k] / if k == 2 { h_max } else { h_box };
        // A planner that diverged (pso.allow_divergent) must not hand NaN to the env: hold.
        *a = if x.is_finite() {
            x.clamp(-1.0, 1.0) as f32
        } else {
            0.0
        };
    }
}
