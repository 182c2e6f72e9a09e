//! Placeholder: replaced by the planner implementation.
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::{LocalView, Planner, PlannerConfig};
use crate::error::{Error, Result};
use crate::rng::Rng;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PsoParams {}

pub struct Pso;

impl Pso {
    pub fn new(_cfg: &PlannerConfig) -> Result<Self> {
        Err(Error::config("pso planner not implemented yet"))
    }
}

impl Planner for Pso {
    fn plan(&self, _view: &LocalView, _rng: &mut Rng) -> Vector3<f64> {
        Vector3::zeros()
    }
}
