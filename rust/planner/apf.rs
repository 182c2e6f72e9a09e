//! Artificial potential field baseline (paper §3.2, SPEC §8), Khatib-style:
//!
//! ```text
//! u_i = − k_a (r_i − d_p) r̂_i                                        attraction to the ring
//!       − k_f Σ_j (d_ij − d*_ij) (x_i − x_j)/d_ij                    formation springs
//!       + k_r Σ_{d_ij < ρ0} (1/d_ij − 1/ρ0) (1/d_ij²) (x_i − x_j)/d_ij   repulsion
//! h   = clip(gain_time · u_i)
//! ```
//!
//! with r_i = ‖x_i − P_d‖, r̂_i = (x_i − P_d)/r_i, d_ij = ‖x_i − x_j‖ and d*_ij the desired
//! distance. u_i is the negative gradient of ½k_a(r − d_p)² + ½k_f Σ(d − d*)² + Khatib's
//! ½k_r(1/d − 1/ρ0)², so the displacement is a gradient step on that potential.
//!
//! Choices, documented here because the paper gives only the name:
//! - Distances are horizontal in planar mode, as in the PSO cost.
//! - Bounds: the per-axis box and the h_max cap of eq. 11, but not the h_min floor
//!   ([`cap_displacement`]): the gradient step shrinks as the fleet converges, and a forced
//!   0.2 m minimum step would make it overshoot and circle instead of settling. In 3-D
//!   planning h_z is bounded by h_max and the reference kept above the floor clearance
//!   (`sim.min_altitude`), as for the PSO (SPEC §4).
//! - Dead-band (`dead_band`, on by default): the PSO's test, Λ_i(0) < Λ_min ⇒ h = 0, with the
//!   PSO's cost Λ_i. The gradient step alone only creeps towards the formation (ever smaller
//!   steps); the dead-band makes APF stop as PSO does, with PSO's final accuracy. The price: once
//!   two agents are inside their dead-bands the third can come to rest at its own equilibrium
//!   against them with Λ_i slightly above Λ_min (in 3-agent closed-loop tests this happened in
//!   most runs; the fleet is at rest with |D_I − d_ij| ≈ 0.03 m, inside SPEC §7's 0.1 m).
//!   Without it APF converges to the exact formation asymptotically.
//! - Failed members follow eq. 13: δ_j = 0 drops j, unless `failed_as_obstacle`, in which case
//!   only the repulsion term acts on it.
//! - Degenerate geometry: at the target itself r̂ is undefined and +x is taken; a neighbour at
//!   exactly the agent's position gives no direction and is skipped.
//!
//! Deterministic: the `rng` is not used.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::cost::{cap_displacement, in_dead_band, project};
use super::{lowest_h_z, Floor, LocalView, Planner, PlannerConfig};
use crate::error::Result;
use crate::limits::check;
use crate::params::CostParams;
use crate::rng::Rng;

/// APF gains (SPEC §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApfParams {
    /// Attraction to the target ring k_a, 1/s² per m of ring error (1).
    pub k_a: f64,
    /// Formation spring k_f towards the desired pair distances (0.5).
    pub k_f: f64,
    /// Repulsion gain k_r, m³ (0.2).
    pub k_r: f64,
    /// Repulsion range ρ0, m (1).
    pub rho0: f64,
    /// Time that turns the field into a displacement, h = gain_time · u, s (0.5).
    pub gain_time: f64,
    /// Stop (h = 0) when Λ_i(0) < Λ_min, as the PSO does.
    pub dead_band: bool,
}

impl Default for ApfParams {
    fn default() -> Self {
        Self {
            k_a: 1.0,
            k_f: 0.5,
            k_r: 0.2,
            rho0: 1.0,
            gain_time: 0.5,
            dead_band: true,
        }
    }
}

impl ApfParams {
    pub fn validate(&self) -> Result<()> {
        check("apf.k_a", self.k_a)?;
        check("apf.k_f", self.k_f)?;
        check("apf.k_r", self.k_r)?;
        check("apf.rho0", self.rho0)?;
        check("apf.gain_time", self.gain_time)
    }
}

/// The APF baseline planner.
#[derive(Debug, Clone)]
pub struct Apf {
    cost: CostParams,
    planar: bool,
    params: ApfParams,
    /// 3-D planning's floor clearance (`PlannerConfig::floor`).
    floor: Option<Floor>,
}

impl Apf {
    pub fn new(cfg: &PlannerConfig) -> Result<Self> {
        cfg.validate_shared()?;
        cfg.apf.validate()?;
        Ok(Self {
            cost: cfg.cost.clone(),
            planar: cfg.planar,
            params: cfg.apf.clone(),
            floor: cfg.floor,
        })
    }

    /// The field u_i of SPEC §8, m/s (before the gain time and the bounds).
    pub fn field(&self, view: &LocalView) -> Vector3<f64> {
        let p = &self.params;
        // x_i − P_d: the observation holds P_d − x_i.
        let away = -project(&view.to_target, self.planar);
        let r = away.norm();
        let r_hat = if r > 1e-9 { away / r } else { Vector3::x() };
        let mut u = -p.k_a * (r - view.target_distance) * r_hat;
        let range2 = self.cost.neighbour_range * self.cost.neighbour_range;
        for n in &view.neighbours {
            let rel = -project(&n.rel_pos, self.planar); // x_i − x_j
            let d2 = rel.norm_squared();
            // Eq. 1 range (defensive: the observation already filters); NaN is dropped too.
            if d2.is_nan() || d2 > range2 || d2 < 1e-18 {
                continue;
            }
            let d = d2.sqrt();
            let dir = rel / d;
            if n.alive {
                u -= p.k_f * (d - n.desired) * dir;
            } else if !self.cost.failed_as_obstacle {
                continue;
            }
            if d < p.rho0 {
                u += p.k_r * (1.0 / d - 1.0 / p.rho0) / d2 * dir;
            }
        }
        u
    }
}

impl Planner for Apf {
    fn plan(&self, view: &LocalView, _rng: &mut Rng) -> Vector3<f64> {
        if self.params.dead_band && in_dead_band(view, &self.cost, self.planar) {
            return Vector3::zeros();
        }
        let u = self.field(view);
        // A non-finite view carries no usable information: hold position.
        if !u.iter().all(|c| c.is_finite()) {
            return Vector3::zeros();
        }
        let floor = lowest_h_z(self.floor.as_ref(), self.planar, view);
        cap_displacement(&(self.params.gain_time * u), &self.cost, self.planar, floor)
    }
}

#[cfg(test)]
mod tests {
    use super::super::cost::testkit::{
        config, d_ij3, neighbour, rng, run, starts, v, view, Tracking, D_P, PD,
    };
    use super::*;

    fn apf() -> Apf {
        Apf::new(&config()).unwrap()
    }

    #[test]
    fn field_matches_hand_computation() {
        // Agent at (3, 0) from the target (to_target = (−3, 0)): r = 3, r̂ = (1, 0),
        //   attraction −1·(3 − 1.9)·(1, 0) = (−1.1, 0).
        // Neighbour at rel (0, 0.5): x_i − x_j = (0, −0.5), d = 0.5, dir = (0, −1);
        //   spring −0.5·(0.5 − 3.291)·(0, −1) = (0, −1.3956);
        //   repulsion 0.2·(1/0.5 − 1)/0.25·(0, −1) = (0, −0.8).
        let w = view(v(-3.0, 0.0), vec![neighbour(v(0.0, 0.5), d_ij3(), true)]);
        let u = apf().field(&w);
        let spring = -0.5 * (0.5 - d_ij3());
        assert!((u - v(-1.1, -spring - 0.8)).norm() < 1e-12, "{u}");
    }

    #[test]
    fn moves_towards_the_ring_from_outside_and_inside() {
        let p = apf();
        // Outside: 4 m from the target along +x → step towards it (box-limited).
        let h = p.plan(&view(v(-4.0, 0.0), vec![]), &mut rng(0));
        assert_eq!(h, v(-0.4, 0.0));
        // Inside: 1 m from the target → away from it, 0.5·1·(1.9 − 1) = 0.45 → box 0.4.
        let h = p.plan(&view(v(-1.0, 0.0), vec![]), &mut rng(0));
        assert_eq!(h, v(0.4, 0.0));
        // Close to the ring: a small step, no h_min floor (0.5·0.3 = 0.15 < 0.2).
        let h = p.plan(&view(v(-2.2, 0.0), vec![]), &mut rng(0));
        assert!((h - v(-0.15, 0.0)).norm() < 1e-12, "{h}");
        // At the target itself: a defined step along +x.
        let h = p.plan(&view(Vector3::zeros(), vec![]), &mut rng(0));
        assert_eq!(h, v(0.4, 0.0));
    }

    #[test]
    fn pushes_apart_agents_that_are_too_close() {
        // On the ring (no attraction) with a neighbour 0.4 m away along +y.
        let w = view(v(-D_P, 0.0), vec![neighbour(v(0.0, 0.4), d_ij3(), true)]);
        let h = apf().plan(&w, &mut rng(0));
        assert!(h.y < -0.3, "{h}");
        // Both members of the pair move apart (the view from the other side).
        let w = view(v(-D_P, -0.4), vec![neighbour(v(0.0, -0.4), d_ij3(), true)]);
        assert!(apf().plan(&w, &mut rng(0)).y > 0.3);
    }

    #[test]
    fn failed_members_follow_eq_13() {
        let failed = neighbour(v(0.0, 0.4), d_ij3(), false);
        let w = view(v(-D_P, 0.0), vec![failed]);
        // Dropped: on the ring with nothing else, the agent is in the dead-band.
        assert_eq!(apf().plan(&w, &mut rng(0)), Vector3::zeros());
        // As an obstacle: repulsion only, 0.2·(1/0.4 − 1)/0.16 = 1.875 away → −0.4 in y.
        let mut cfg = config();
        cfg.cost.failed_as_obstacle = true;
        let p = Apf::new(&cfg).unwrap();
        assert!((p.field(&w) - v(0.0, -1.875)).norm() < 1e-12);
        assert_eq!(p.plan(&w, &mut rng(0)), v(0.0, -0.4));
    }

    #[test]
    fn dead_band_and_degenerate_inputs() {
        let p = apf();
        let on = view(v(-1.95, 0.0), vec![neighbour(v(0.0, 3.3), 3.3, true)]);
        assert_eq!(p.plan(&on, &mut rng(0)), Vector3::zeros());
        let same = view(
            v(-3.0, 0.0),
            vec![neighbour(Vector3::zeros(), d_ij3(), true)],
        );
        assert!(p.plan(&same, &mut rng(0)).iter().all(|c| c.is_finite()));
        let nan = view(v(f64::NAN, 0.0), vec![]);
        assert_eq!(p.plan(&nan, &mut rng(0)), Vector3::zeros());
    }

    #[test]
    fn rejects_bad_gains() {
        let mut cfg = config();
        cfg.apf.rho0 = 0.0;
        let msg = Apf::new(&cfg).unwrap_err().to_string();
        assert!(msg.contains("apf.rho0"), "{msg}");
        cfg.apf.rho0 = 1.0;
        cfg.apf.k_a = -1.0;
        assert!(Apf::new(&cfg).is_err());
    }

    #[test]
    fn closed_loop_three_agents() {
        // With the dead-band APF settles as accurately as the PSO (same bounds as the PSO
        // test: the fleet criterion of SPEC §7 and the dead-band's per-agent bounds), but the
        // last agent may rest just outside its dead-band (see the module doc), so "at rest" is
        // asserted instead of "every agent in the dead-band".
        let cfg = config();
        let p = apf();
        let dead_band_e = (cfg.cost.lambda_min / cfg.cost.rho).sqrt();
        for tracking in [Tracking::Perfect, PD] {
            for seed in 0..10 {
                let out = run(&p, &cfg, &starts(3, seed), 300, tracking, seed);
                let s = out.summary();
                let ctx = format!("{tracking:?} seed {seed}: {s}");
                assert!(s.d_t_err.abs() <= 0.05, "{ctx}");
                assert!(s.d_i_err.abs() <= 0.1, "{ctx}");
                assert!(s.worst_target < dead_band_e, "{ctx}");
                assert!(s.worst_pair < 0.25, "{ctx}");
                assert!(s.min_pair > 0.5, "{ctx}");
                assert!(s.last_step < 1e-3, "{ctx}");
            }
        }
    }

    #[test]
    fn closed_loop_without_dead_band_converges() {
        // The gradient flow alone reaches the formation: with perfect tracking within 1 mm in
        // 300 plans; behind the position loop the tangential mode is slower, and over 20 seeds
        // the worst agent is still 0.07 m off the ring and the worst pair 0.11 m off at 30 s.
        let mut cfg = config();
        cfg.apf.dead_band = false;
        let p = Apf::new(&cfg).unwrap();
        for (tracking, tol) in [(Tracking::Perfect, 1e-3), (PD, 0.15)] {
            for seed in 0..10 {
                let s = run(&p, &cfg, &starts(3, seed), 300, tracking, seed).summary();
                let ctx = format!("{tracking:?} seed {seed}: {s}");
                assert!(s.worst_target < tol && s.worst_pair < tol, "{ctx}");
                assert!(s.min_pair > 0.5, "{ctx}");
            }
        }
    }

    #[test]
    #[ignore = "timing, run with --ignored --nocapture in release"]
    fn timing() {
        let p = apf();
        let w = view(
            v(4.0, 3.0),
            vec![
                neighbour(v(1.0, 0.8), d_ij3(), true),
                neighbour(v(-2.0, 1.5), d_ij3(), true),
            ],
        );
        let mut r = rng(1);
        let mut best = f64::INFINITY;
        let mut acc = 0.0;
        for _ in 0..20 {
            let t = std::time::Instant::now();
            for _ in 0..10_000 {
                acc += p.plan(std::hint::black_box(&w), &mut r).x;
            }
            best = best.min(t.elapsed().as_secs_f64() * 1e2);
        }
        println!("APF: {best:.2} µs/plan (2 neighbours) [{acc:.1}]");
    }

    #[test]
    #[ignore = "statistics over 20 seeds, run with --ignored --nocapture"]
    fn closed_loop_statistics() {
        for dead_band in [true, false] {
            let mut cfg = config();
            cfg.apf.dead_band = dead_band;
            let p = Apf::new(&cfg).unwrap();
            for tracking in [Tracking::Perfect, PD] {
                for seed in 0..20 {
                    let s = run(&p, &cfg, &starts(3, seed), 300, tracking, seed).summary();
                    println!("dead_band {dead_band} {tracking:?} seed {seed}: {s}");
                }
            }
        }
    }
}
