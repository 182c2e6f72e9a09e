//! Placeholder: replaced by the planner implementation.
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::{LocalView, Planner, PlannerConfig};
use crate::error::{Error, Result};
use crate::rng::Rng;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ApfParams {}

pub struct Apf;

impl Apf {
    pub fn new(_cfg: &PlannerConfig) -> Result<Self> {
        Err(Error::config("apf planner not implemented yet"))
    }
}

impl Planner for Apf {
    fn plan(&self, _view: &LocalView, _rng: &mut Rng) -> Vector3<f64> {
        Vector3::zeros()
    }
}
