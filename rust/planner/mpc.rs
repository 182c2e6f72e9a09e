//! Placeholder: replaced by the planner implementation.
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::{LocalView, Planner, PlannerConfig};
use crate::error::{Error, Result};
use crate::rng::Rng;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MpcParams {}

pub struct Mpc;

impl Mpc {
    pub fn new(_cfg: &PlannerConfig) -> Result<Self> {
        Err(Error::config("mpc planner not implemented yet"))
    }
}

impl Planner for Mpc {
    fn plan(&self, _view: &LocalView, _rng: &mut Rng) -> Vector3<f64> {
        Vector3::zeros()
    }
}
