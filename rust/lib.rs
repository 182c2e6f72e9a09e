//! uav_env core: batched quaternion quadrotor fleets with the local controllers and the
//! distributed PSO planner of Liu et al., "A multi-UAV distributed path planning algorithm"
//! (Telecommunication Engineering 2023). Equation numbers (eq. N) are the paper's; SPEC §N
//! refers to the project's technical specification.
//!
//! Layout: `params` (airframes, config), `dynamics` (eq. 19), `control` (eqs. 20–22),
//! `planner` (eqs. 1–18 and the APF/MPC baselines), `scenario` (targets, disturbances),
//! `observe` (observation layout), `state` (a fleet's state as a value), `stages` (the step's
//! stage functions), `outputs` (the output table), `batch` (the stepped fleets), `simd` (SIMD lanes and the
//! run-time kernel choice), `metrics`, `rng`, `error`;
//! `python` holds the only pyo3 code.

// Struct-of-arrays code indexes several per-agent arrays with one agent index; zipping five
// iterators would say the same thing less clearly.
#![allow(clippy::needless_range_loop)]

pub mod batch;
pub mod control;
pub mod dynamics;
pub mod error;
pub mod limits;
pub mod metrics;
pub mod neighbours;
pub mod observe;
pub mod outputs;
pub mod params;
pub mod planner;
pub mod python;
pub mod rng;
pub mod scenario;
pub mod simd;
pub mod stages;
pub mod state;

pub use batch::{AutoReset, Batch, Status};
pub use error::{Error, Result};
pub use outputs::OwnedOutputs;
pub use params::Config;
