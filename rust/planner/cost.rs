//! The local cost (eqs. 1, 7, 8, 13). Interim version; the planner branch replaces it.
use nalgebra::Vector3;

use super::LocalView;
use crate::params::CostParams;

#[inline]
fn dist(v: &Vector3<f64>, planar: bool) -> f64 {
    if planar {
        v.x.hypot(v.y)
    } else {
        v.norm()
    }
}

/// Λ_i(h) of eq. 13.
pub fn local_cost(view: &LocalView, h: &Vector3<f64>, cost: &CostParams, planar: bool) -> f64 {
    let mut l = cost.rho
        * cost
            .phi
            .eval(dist(&(view.to_target - h), planar) - view.target_distance);
    for n in &view.neighbours {
        if !n.alive {
            continue;
        }
        let d = dist(&(n.rel_pos - h), planar);
        let a = 1.0 + ((cost.c - d) / cost.sigma).exp();
        l += a * cost.phi.eval(d - n.desired);
    }
    l
}
