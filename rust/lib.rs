//! uav_env core: batched quaternion quadrotor fleets with the local controllers and the
//! distributed PSO planner of Liu et al., "A multi-UAV distributed path planning algorithm"
//! (Telecommunication Engineering 2023). Equation numbers (eq. N) are the paper's; SPEC §N
//! refers to the project's technical specification.

pub mod error;
pub mod observe;
pub mod params;
pub mod planner;
pub mod rng;

pub use error::{Error, Result};
