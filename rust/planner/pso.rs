//! The paper's planner: particle swarm optimisation of the local cost Λ_i over the bounded
//! displacement h (eqs. 14–18, SPEC §5).
//!
//! Per plan: if Λ_i(0) < Λ_min the answer is h* = 0 (the dead-band of the algorithm box).
//! Otherwise a swarm of `particles` candidates h is evaluated, then moved `iterations` times by
//!
//! ```text
//! V ← a·V + b1·r1·(P1 − x) + b2·r2·(P2 − x);   x ← x + V                         (eq. 14)
//! ```
//!
//! with r1, r2 ~ U[0, 1) drawn per component, P1 the particle's own best and P2 the swarm best.
//! P2 is updated once per round (synchronous PSO): a round's moves are then independent of each
//! other's evaluations, which lets the evaluations overlap and makes a plan ~20 % faster.
//! The deterministic variant (eqs. 15–16) fixes r1 = r2 = ½, which is V ← a·V + b·(P − x) with
//! P = (b1·P1 + b2·P2)/(b1 + b2) and b = (b1 + b2)/2 written out without the division.
//!
//! Bounds: after every move the position is put back into the eq. 11 region
//! ([`clamp_displacement`]) and the velocity is set to the move actually made, so a particle
//! pressed against the box does not keep an outward velocity it can never use. In 3-D planning
//! [SPEC §4 choice] h_z is bounded by the norm cap h_max (not the ±h_box box) and from below by
//! the floor clearance (`sim.min_altitude`): the reference altitude x_i,z + h_z of every
//! candidate is at least the clearance before it is evaluated.
//!
//! Seeding [SPEC §5 choice]: particles start uniformly in the box (then bounded) with zero
//! velocity; particle 0 starts at the previous h* (when it was nonzero) and particle 1 at the
//! step towards the nearest point of the target ring, so a plan is never worse than repeating
//! the last step or heading straight for the ring. All randomness comes from the agent's own
//! planner stream, so a plan is reproducible from the seed.
//!
//! Settling inside the dead-band [SPEC §10 choice, `settle` > 0; the default for n > 3, off for
//! the paper's n ≤ 3]: an agent with Λ_i(0) < Λ_min does not stop at once. It runs the same
//! search with the h_min floor waived (‖h‖ ∈ (0, h_max] inside the box) and holds (h* = 0) only
//! once the best displacement found lowers Λ_i by less than `settle`·Λ_min; outside the
//! dead-band the paper's rule is unchanged. Λ_i is an exact potential game (agent i's gradient of
//! ρΣ_i φ_target + Σ_pairs a_ij φ is its own ∂Λ_i), so settling is a descent of one potential by
//! all agents together. With more than two neighbours per agent a ring carries spacing errors
//! that only a collective motion removes (at n = 24: half the ring compressed, half stretched,
//! ±6 % gaps): stopping every agent as soon as Λ_i(0) < Λ_min froze that stress in with
//! Λ_i ≈ Λ_min everywhere, so the last agents could not get below Λ_min by their own move and
//! hopped around their optimum for the rest of the episode (docs/SCALING.md). A settling agent
//! runs a search every plan; once it holds, it re-checks with a local quadratic model of Λ_i
//! (a few evaluations, [`Pso::still_settled`]) and searches again only when that model finds a
//! step within 5 cm gaining at least the tolerance.
//!
//! The order guard [SPEC §10 choice, `keep_order`; the default for n > 3]: every candidate's
//! cost carries a penalty when it would take the agent more than half-way towards a bounding
//! neighbour's ray around the target ([`CostModel::with_order_guard`]), so ring neighbours keep
//! their order on the approach; the dead-band test reads Λ_i(0) without it.
//!
//! The swarm lives in a thread-local scratch buffer: after the first plan on a thread, planning
//! does not allocate.

use std::cell::RefCell;

use nalgebra::{SMatrix, SVector, Vector3};
use rand::RngExt;
use serde::{Deserialize, Serialize};

use super::cost::{clamp_axes, project, CostModel};
use super::{lowest_h_z, Floor, LocalView, Planner, PlannerConfig};
use crate::error::{Error, Result};
use crate::limits::{check, check_count, MAX_PSO_EVALUATIONS};
use crate::params::CostParams;
use crate::rng::Rng;

/// PSO settings (SPEC §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PsoParams {
    /// Swarm size (paper: 80).
    pub particles: usize,
    /// Update rounds after the initial evaluation [choice: 30].
    pub iterations: usize,
    /// Inertia a of eq. 14 (Trelea's set: 0.729).
    pub inertia: f64,
    /// Attraction b1 to the particle's own best (1.494).
    pub b1: f64,
    /// Attraction b2 to the swarm best (1.494).
    pub b2: f64,
    /// The deterministic update of eqs. 15–16 (r1 = r2 = ½) instead of eq. 14.
    pub deterministic: bool,
    /// Accept (a, b) outside the convergence region of eq. 18.
    pub allow_divergent: bool,
    /// Settling inside the dead-band [SPEC §10 choice]: 0 stops an agent as soon as
    /// Λ_i(0) < Λ_min (the paper); s > 0 lets it keep searching there without the h_min floor
    /// until the best displacement gains less than s·Λ_min. Scenario default: 0 for n ≤ 3,
    /// [`crate::params::SWARM_SETTLE`] for n > 3.
    #[serde(default)]
    pub settle: f64,
    /// The order guard [SPEC §10 choice, `CostModel::with_order_guard`]: a candidate may not
    /// take the agent more than half-way (less a margin) to the ray, from the target, of the
    /// ring neighbours it lies between (or of the nearest neighbour in view on each side), so
    /// ring neighbours cannot swap places on the approach. Scenario default: off for n ≤ 3
    /// (the paper), on for n > 3.
    #[serde(default)]
    pub keep_order: bool,
}

impl Default for PsoParams {
    fn default() -> Self {
        Self {
            particles: 80,
            iterations: 30,
            inertia: 0.729,
            b1: 1.494,
            b2: 1.494,
            deterministic: false,
            allow_divergent: false,
            settle: 0.0,
            keep_order: false,
        }
    }
}

/// The eigenvalues of A_PSO (eq. 17) for a = `inertia`, b = (b1 + b2)/2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Convergence {
    /// |λ1|, |λ2|, the moduli of the roots of λ² − (a − b + 1)λ + a = 0 (eq. 18).
    pub moduli: [f64; 2],
    /// Both moduli below 1: a particle's deterministic dynamics settle at P.
    pub converges: bool,
}

/// Eigenvalue moduli of eq. 18 for inertia a and mean attraction b.
pub fn convergence(a: f64, b: f64) -> Convergence {
    let s = a - b + 1.0;
    let disc = s * s - 4.0 * a;
    let moduli = if disc >= 0.0 {
        let r = disc.sqrt();
        [((s + r) / 2.0).abs(), ((s - r) / 2.0).abs()]
    } else {
        // Complex pair: both have modulus √(product of roots) = √a.
        [a.sqrt(); 2]
    };
    Convergence {
        moduli,
        converges: moduli[0] < 1.0 && moduli[1] < 1.0,
    }
}

/// The closed form of eq. 18's convergence region: |a| < 1 and 0 < b < 2(a + 1).
pub fn in_convergence_region(a: f64, b: f64) -> bool {
    a.abs() < 1.0 && b > 0.0 && b < 2.0 * (a + 1.0)
}

impl PsoParams {
    /// Reject a swarm that cannot run, or (unless `allow_divergent`) one whose particles do not
    /// converge (eq. 18).
    pub fn validate(&self) -> Result<()> {
        check_count("pso.particles", self.particles)?;
        check_count("pso.iterations", self.iterations)?;
        if self.particles * self.iterations > MAX_PSO_EVALUATIONS {
            return Err(Error::config(format!(
                "pso.particles · pso.iterations = {} · {} cost evaluations per plan must be <= \
                 {MAX_PSO_EVALUATIONS} (the paper's 80 · 30 = 2400): one expert call would run \
                 for minutes",
                self.particles, self.iterations
            )));
        }
        for (name, v) in [
            ("pso.inertia", self.inertia),
            ("pso.b1", self.b1),
            ("pso.b2", self.b2),
            ("pso.settle", self.settle),
        ] {
            check(name, v)?;
        }
        let a = self.inertia;
        let b = 0.5 * (self.b1 + self.b2);
        if !self.allow_divergent && !in_convergence_region(a, b) {
            let m = convergence(a, b).moduli;
            return Err(Error::config(format!(
                "PSO parameters a = pso.inertia = {a}, b = (pso.b1 + pso.b2)/2 = {b} are outside \
                 the convergence region of eq. 18 (|a| < 1 and 0 < b < 2(a + 1) = {}): the \
                 eigenvalue moduli are {:.3} and {:.3}; set pso.allow_divergent = true to run \
                 anyway",
                2.0 * (a + 1.0),
                m[0],
                m[1]
            )));
        }
        Ok(())
    }
}

/// The paper's PSO planner.
#[derive(Debug, Clone)]
pub struct Pso {
    cost: CostParams,
    /// The bounds of a settling search: `cost` with the h_min floor waived.
    settle_cost: CostParams,
    planar: bool,
    params: PsoParams,
    /// 3-D planning's floor clearance (`PlannerConfig::floor`).
    floor: Option<Floor>,
}

/// Particle storage, reused across plans (thread-local). Positions on the planned axes only.
#[derive(Debug, Default)]
struct Swarm<const D: usize> {
    x: Vec<[f64; D]>,
    v: Vec<[f64; D]>,
    best: Vec<[f64; D]>,
    best_cost: Vec<f64>,
}

thread_local! {
    static SWARM2: RefCell<Swarm<2>> = RefCell::new(Swarm::default());
    static SWARM3: RefCell<Swarm<3>> = RefCell::new(Swarm::default());
}

/// The displacement to the nearest point of the target ring (sphere in 3-D),
/// to_target·(1 − d_p/r): towards the target from outside, away from it from inside. At the
/// target itself every ring point is nearest; +x is taken.
pub fn ring_step(view: &LocalView, planar: bool) -> Vector3<f64> {
    let t = project(&view.to_target, planar);
    let r = t.norm();
    if r > 1e-9 {
        t * (1.0 - view.target_distance / r)
    } else {
        Vector3::new(-view.target_distance, 0.0, 0.0)
    }
}

/// Four U[0, 1) draws from one 64-bit output (16 bits each): r1, r2 only scale the attraction
/// terms of eq. 14, so 2⁻¹⁶ resolution is ample, and one generator call serves two axes.
#[inline]
fn uniform_quad(rng: &mut Rng) -> [f64; 4] {
    const SCALE: f64 = 1.0 / 65_536.0;
    let u = rng.random::<u64>();
    std::array::from_fn(|k| f64::from((u >> (16 * k)) as u16) * SCALE)
}

impl Pso {
    pub fn new(cfg: &PlannerConfig) -> Result<Self> {
        cfg.validate_shared()?;
        cfg.pso.validate()?;
        Ok(Self {
            cost: cfg.cost.clone(),
            settle_cost: CostParams {
                h_min: 0.0,
                ..cfg.cost.clone()
            },
            planar: cfg.planar,
            params: cfg.pso.clone(),
            floor: cfg.floor,
        })
    }

    /// Uniform in the box ±h_box (in 3-D, h_z in ±h_max: the norm cap is its bound, SPEC §4),
    /// then bounded.
    fn random_particle<const D: usize>(rng: &mut Rng, bounds: &CostParams, floor: f64) -> [f64; D] {
        let h: [f64; D] = std::array::from_fn(|k| {
            let half = if k == 2 { bounds.h_max } else { bounds.h_box };
            half * (2.0 * rng.random::<f64>() - 1.0)
        });
        clamp_axes(&h, bounds, floor)
    }

    /// Whether a settled agent can keep holding: the quadratic model of Λ_i around h = 0 (central
    /// differences with a 1 cm step, 2D + D(D−1)/2 evaluations) is convex there and its
    /// minimum lies within 5 cm and gains less than the settling tolerance. Anything else (a
    /// neighbour moved, the model is not convex) sends the agent back to the full search.
    fn still_settled<const D: usize>(&self, model: &CostModel, here: f64) -> bool {
        const STEP: f64 = 0.01;
        const REACH: f64 = 0.05;
        let at = |k: usize, sk: f64, l: usize, sl: f64| {
            let mut h = [0.0; D];
            h[k] += sk;
            h[l] += sl;
            model.eval_axes(&h)
        };
        let mut g = SVector::<f64, D>::zeros();
        let mut hess = SMatrix::<f64, D, D>::zeros();
        let mut plus = [0.0; D];
        for k in 0..D {
            let (p, m) = (at(k, STEP, k, 0.0), at(k, -STEP, k, 0.0));
            plus[k] = p;
            g[k] = (p - m) / (2.0 * STEP);
            hess[(k, k)] = (p - 2.0 * here + m) / (STEP * STEP);
        }
        for k in 0..D {
            for l in k + 1..D {
                let c = (at(k, STEP, l, STEP) - plus[k] - plus[l] + here) / (STEP * STEP);
                hess[(k, l)] = c;
                hess[(l, k)] = c;
            }
        }
        let Some(chol) = hess.cholesky() else {
            return false;
        };
        let newton = chol.solve(&(-g));
        let gain = -0.5 * g.dot(&newton);
        gain.is_finite()
            && gain < self.params.settle * self.cost.lambda_min
            && newton.norm() <= REACH
    }

    /// The swarm search on the planned axes (D = 2 planar, 3 otherwise) within the eq. 11
    /// region of `bounds` and above the lowest h_z `floor` (3-D only): the best h found and its
    /// Λ_i. Every candidate is bounded before it is evaluated, so the optimum respects both.
    fn search<const D: usize>(
        &self,
        model: &CostModel,
        bounds: &CostParams,
        floor: f64,
        view: &LocalView,
        rng: &mut Rng,
        s: &mut Swarm<D>,
    ) -> (Vector3<f64>, f64) {
        let n = self.params.particles;
        let (a, b1, b2) = (self.params.inertia, self.params.b1, self.params.b2);
        s.x.resize(n, [0.0; D]);
        s.v.resize(n, [0.0; D]);
        s.best.resize(n, [0.0; D]);
        s.best_cost.resize(n, 0.0);

        let axes = |h: &Vector3<f64>| -> [f64; D] { std::array::from_fn(|k| h[k]) };
        let mut g = [0.0; D];
        let mut g_cost = f64::INFINITY;
        let seeds = [
            clamp_axes(&axes(&view.last_h), bounds, floor),
            clamp_axes(&axes(&ring_step(view, self.planar)), bounds, floor),
        ];
        for k in 0..n {
            // h = 0 is the dead-band's answer only: a zero seed would let the swarm stop an
            // agent outside the dead-band, so it is replaced by a random particle.
            let x = match seeds.get(k) {
                Some(h) if *h != [0.0; D] => *h,
                _ => Self::random_particle(rng, bounds, floor),
            };
            let c = model.eval_axes(&x);
            s.x[k] = x;
            s.v[k] = [0.0; D];
            s.best[k] = x;
            s.best_cost[k] = c;
            if c < g_cost || k == 0 {
                g = x;
                g_cost = c;
            }
        }

        for _ in 0..self.params.iterations {
            // One synchronous round: every particle moves against this round's P2, then all are
            // evaluated and the bests updated (so P2 changes between rounds, not within one).
            for ((x, vel), p1) in s.x.iter_mut().zip(s.v.iter_mut()).zip(s.best.iter()) {
                let mut moved = *x;
                let mut r = [0.5; 4];
                for d in 0..D {
                    // (r1, r2) for this axis: a fresh quad every second axis.
                    if !self.params.deterministic && d % 2 == 0 {
                        r = uniform_quad(rng);
                    }
                    let (r1, r2) = (r[2 * (d % 2)], r[2 * (d % 2) + 1]);
                    // Eq. 14 (eqs. 15–16 with r = ½).
                    vel[d] = a * vel[d] + b1 * r1 * (p1[d] - x[d]) + b2 * r2 * (g[d] - x[d]);
                    moved[d] += vel[d];
                }
                // Back into the eq. 11 region; the velocity becomes the move actually made.
                let moved = clamp_axes(&moved, bounds, floor);
                for d in 0..D {
                    vel[d] = moved[d] - x[d];
                }
                *x = moved;
            }
            let mut round_best = (g_cost, g);
            // Four particles per evaluation (SIMD lanes); a short last chunk repeats its first.
            for ((xs, p1s), p1_costs) in
                s.x.chunks(4)
                    .zip(s.best.chunks_mut(4))
                    .zip(s.best_cost.chunks_mut(4))
            {
                let quad: [[f64; D]; 4] = std::array::from_fn(|k| xs[k.min(xs.len() - 1)]);
                let costs = model.eval_axes4(&quad);
                for (k, x) in xs.iter().enumerate() {
                    let c = costs[k];
                    if c < p1_costs[k] {
                        p1_costs[k] = c;
                        p1s[k] = *x;
                        if c < round_best.0 {
                            round_best = (c, *x);
                        }
                    }
                }
            }
            (g_cost, g) = round_best;
        }
        let mut h = Vector3::zeros();
        for d in 0..D {
            h[d] = g[d];
        }
        (h, g_cost)
    }
}

impl Planner for Pso {
    fn plan(&self, view: &LocalView, rng: &mut Rng) -> Vector3<f64> {
        let mut model = CostModel::new(view, &self.cost, self.planar);
        if self.params.keep_order {
            model = model.with_order_guard();
        }
        let zero = Vector3::zeros();
        // Dead-band (algorithm box), on Λ_i(0) itself; a non-finite view carries no usable
        // information, so the agent holds its position rather than acting on it.
        let lambda0 = model.eval_unguarded(&zero);
        if !lambda0.is_finite() {
            return zero;
        }
        let in_band = lambda0 < self.cost.lambda_min;
        // With the order guard, staying put costs its penalty where the agent is too close in
        // angle to a neighbour (`CostModel::with_order_guard`); otherwise this is Λ_i(0).
        let here = lambda0 + model.guard_penalty(&zero);
        if in_band && self.params.settle == 0.0 {
            return Vector3::zeros();
        }
        // An agent that held last period keeps holding while a local model finds no step worth
        // taking, without a new search (module docs).
        if in_band && view.last_h == Vector3::zeros() {
            let still = if self.planar {
                self.still_settled::<2>(&model, here)
            } else {
                self.still_settled::<3>(&model, here)
            };
            if still {
                return Vector3::zeros();
            }
        }
        // Settling (module docs): inside the dead-band the search runs without the h_min floor.
        let bounds = if in_band {
            &self.settle_cost
        } else {
            &self.cost
        };
        let (h, best) = if self.planar {
            SWARM2.with_borrow_mut(|s| {
                self.search::<2>(&model, bounds, super::cost::NO_FLOOR, view, rng, s)
            })
        } else {
            let floor = lowest_h_z(self.floor.as_ref(), false, view);
            SWARM3.with_borrow_mut(|s| self.search::<3>(&model, bounds, floor, view, rng, s))
        };
        if in_band && here - best < self.params.settle * self.cost.lambda_min {
            return Vector3::zeros();
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::super::cost::local_cost;
    use super::super::cost::testkit::{
        config, d_ij3, neighbour, rng, run, starts, v, view, Tracking, D_P, PD,
    };
    use super::*;

    fn pso(cfg: &PlannerConfig) -> Pso {
        Pso::new(cfg).unwrap()
    }

    #[test]
    fn default_parameters_converge() {
        // a = 0.729, b = 1.494: a − b + 1 = 0.235, discriminant 0.235² − 4·0.729 < 0, so the
        // roots are complex with modulus √0.729 = 0.8538 < 1.
        let c = convergence(0.729, 1.494);
        assert!(c.converges);
        assert!((c.moduli[0] - 0.729f64.sqrt()).abs() < 1e-12);
        assert!(in_convergence_region(0.729, 1.494));
        assert!(PsoParams::default().validate().is_ok());
    }

    #[test]
    fn eigenvalues_agree_with_the_closed_form_region() {
        for i in 0..=40 {
            for j in 0..=50 {
                let a = -1.5 + 3.0 * f64::from(i) / 40.0 + 1e-3;
                let b = -1.0 + 6.0 * f64::from(j) / 50.0 + 1e-3;
                assert_eq!(
                    convergence(a, b).converges,
                    in_convergence_region(a, b),
                    "a = {a}, b = {b}"
                );
            }
        }
    }

    #[test]
    fn divergent_parameters_are_rejected_unless_allowed() {
        let mut cfg = config();
        cfg.pso.inertia = 1.1;
        let msg = Pso::new(&cfg).unwrap_err().to_string();
        assert!(msg.contains("a = pso.inertia = 1.1"), "{msg}");
        assert!(msg.contains("|a| < 1 and 0 < b < 2(a + 1)"), "{msg}");
        assert!(msg.contains("allow_divergent"), "{msg}");
        assert!(!convergence(1.1, 1.494).converges);

        let mut cfg = config();
        cfg.pso.b1 = 5.0;
        cfg.pso.b2 = 5.0;
        let msg = Pso::new(&cfg).unwrap_err().to_string();
        assert!(msg.contains("b = (pso.b1 + pso.b2)/2 = 5"), "{msg}");
        assert!(!convergence(0.729, 5.0).converges);

        cfg.pso.allow_divergent = true;
        assert!(Pso::new(&cfg).is_ok());

        let mut cfg = config();
        cfg.pso.particles = 0;
        assert!(Pso::new(&cfg).is_err());
    }

    #[test]
    fn params_round_trip_through_serde() {
        let p = PsoParams::default();
        let s = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<PsoParams>(&s).unwrap(), p);
        let bad = s.replace("\"b1\"", "\"b3\"");
        assert!(serde_json::from_str::<PsoParams>(&bad).is_err());
    }

    #[test]
    fn dead_band_returns_zero() {
        let cfg = config();
        let w = view(v(1.95, 0.0), vec![neighbour(v(0.0, 3.0), 3.0, true)]);
        assert_eq!(pso(&cfg).plan(&w, &mut rng(1)), Vector3::zeros());
    }

    #[test]
    fn single_agent_goes_to_the_box_edge_towards_the_target() {
        // Target 3 m along x, d_p = 1.9: Λ = 5(‖(3, 0) − h‖ − 1.9)² is smallest where h is
        // closest to (3, 0) inside the box: h* = (0.4, 0), Λ = 5·0.7² = 2.45.
        for deterministic in [false, true] {
            let mut cfg = config();
            cfg.pso.deterministic = deterministic;
            let h = pso(&cfg).plan(&view(v(3.0, 0.0), vec![]), &mut rng(3));
            assert!((h - v(0.4, 0.0)).norm() < 1e-6, "{h}");
        }
        // Diagonal target (3, 1): the nearest box point is the corner (0.4, 0.4).
        let h = pso(&config()).plan(&view(v(3.0, 1.0), vec![]), &mut rng(4));
        assert!((h - v(0.4, 0.4)).norm() < 1e-4, "{h}");
    }

    /// Two neighbours pull the agent off the straight line to the ring, so neither seed is
    /// optimal and the minimum is interior to the bounded region.
    fn pulled_view() -> LocalView {
        view(
            v(2.2, 0.5),
            vec![
                neighbour(v(0.3, 3.6), d_ij3(), true),
                neighbour(v(2.9, -1.5), d_ij3(), true),
            ],
        )
    }

    #[test]
    fn matches_a_brute_force_minimum() {
        let cfg = config();
        let w = pulled_view();
        // Every point of a 1 mm grid over the box that satisfies eq. 11's norm bounds.
        let mut grid_min = f64::INFINITY;
        let mut grid_h = Vector3::zeros();
        for i in -400..=400 {
            for j in -400..=400 {
                let h = v(f64::from(i) * 1e-3, f64::from(j) * 1e-3);
                if (0.2..=0.7).contains(&h.norm()) {
                    let c = local_cost(&w, &h, &cfg.cost, true);
                    if c < grid_min {
                        grid_min = c;
                        grid_h = h;
                    }
                }
            }
        }
        assert!(grid_h.x.abs() < 0.399 && grid_h.y.abs() < 0.399, "{grid_h}");
        for seed in 0..5 {
            let h = pso(&cfg).plan(&w, &mut rng(seed));
            let c = local_cost(&w, &h, &cfg.cost, true);
            assert!(
                c <= grid_min + 1e-6,
                "PSO {c} at {h}, grid {grid_min} at {grid_h}"
            );
            assert!((h - grid_h).norm() < 2e-3, "{h} vs {grid_h}");
        }
    }

    #[test]
    fn reproducible_per_seed() {
        let w = pulled_view();
        let p = pso(&config());
        let a = p.plan(&w, &mut rng(11));
        assert_eq!(a, p.plan(&w, &mut rng(11)));
        assert_ne!(a, p.plan(&w, &mut rng(12)));
        let mut cfg = config();
        cfg.pso.deterministic = true;
        let d = pso(&cfg);
        assert_eq!(d.plan(&w, &mut rng(11)), d.plan(&w, &mut rng(11)));
    }

    #[test]
    fn output_is_always_bounded() {
        let cfg = config();
        let p = pso(&cfg);
        for k in 0..50 {
            let w = view(
                v(f64::from(k) * 0.3 - 7.0, 2.0),
                vec![neighbour(v(0.3, 0.1), 1.0, true)],
            );
            let h = p.plan(&w, &mut rng(k as u64));
            assert!(h.x.abs() <= 0.4 && h.y.abs() <= 0.4 && h.z == 0.0);
            assert!(h == Vector3::zeros() || (0.2 - 1e-12..=0.7).contains(&h.norm()));
        }
    }

    #[test]
    fn non_finite_view_holds_position() {
        let w = view(v(f64::NAN, 0.0), vec![]);
        assert_eq!(pso(&config()).plan(&w, &mut rng(1)), Vector3::zeros());
    }

    fn settling(settle: f64) -> PlannerConfig {
        let mut cfg = config();
        cfg.pso.settle = settle;
        cfg
    }

    #[test]
    fn settling_steps_below_h_min_inside_the_dead_band_then_holds() {
        // 0.1 m outside the ring, no neighbours: Λ(0) = 5·0.1² = 0.05 < Λ_min. The paper holds.
        let near = view(v(2.0, 0.0), vec![]);
        assert_eq!(pso(&config()).plan(&near, &mut rng(1)), Vector3::zeros());
        // Settling: the best step is h = (0.1, 0), shorter than h_min = 0.2 (the floor is
        // waived), and it gains 0.05 > 0.03·Λ_min, so the agent takes it.
        let h = pso(&settling(0.03)).plan(&near, &mut rng(1));
        assert!((h - v(0.1, 0.0)).norm() < 1e-3, "{h}");
        // 1 cm off while still moving (last h ≠ 0): the search's best step gains
        // 5·0.01² = 5e-4 < 0.003, so the agent holds.
        let mut close = view(v(1.91, 0.0), vec![]);
        close.last_h = v(0.05, 0.0);
        assert_eq!(
            pso(&settling(0.03)).plan(&close, &mut rng(1)),
            Vector3::zeros()
        );
        close.last_h = Vector3::zeros();
        // ...unless the tolerance is tighter than the gain (1e-3·Λ_min = 1e-4 < 5e-4).
        let h = pso(&settling(1e-3)).plan(&close, &mut rng(1));
        assert!((h - v(0.01, 0.0)).norm() < 1e-3, "{h}");
        // At settle = 1 no gain inside the dead-band can reach Λ_min: it holds as the paper does.
        assert_eq!(
            pso(&settling(1.0)).plan(&near, &mut rng(1)),
            Vector3::zeros()
        );
    }

    #[test]
    fn a_held_agent_rechecks_with_a_local_model() {
        let p = pso(&settling(0.03));
        let model = |w: &LocalView| CostModel::new(w, &config().cost, true);
        let check =
            |w: &LocalView| p.still_settled::<2>(&model(w), model(w).eval(&Vector3::zeros()));
        // 1 cm off the ring (gain 5e-4) and 1 cm off a neighbour's chord: still settled.
        let ok = view(v(1.91, 0.0), vec![neighbour(v(0.0, 3.0), 3.01, true)]);
        assert!(check(&ok));
        // The neighbour moved 0.1 m: the model's step gains more than 0.003 — search again,
        // and the search moves the agent by less than h_min.
        let moved = view(v(1.91, 0.0), vec![neighbour(v(0.0, 3.0), 3.1, true)]);
        assert!(!check(&moved));
        let h = p.plan(&moved, &mut rng(2));
        assert!(h != Vector3::zeros() && h.norm() < 0.2, "{h}");
        // 0.1 m off the ring: a 0.1 m step gaining 0.05, beyond both the tolerance and the reach.
        assert!(!check(&view(v(2.0, 0.0), vec![])));
        // The model agrees with the search on the unit cases above.
        assert!(check(&view(v(1.91, 0.0), vec![])));
    }

    #[test]
    fn settling_leaves_plans_outside_the_dead_band_unchanged() {
        let w = pulled_view();
        assert!(CostModel::new(&w, &config().cost, true).eval(&Vector3::zeros()) > 0.1);
        for seed in 0..5 {
            let paper = pso(&config()).plan(&w, &mut rng(seed));
            assert_eq!(pso(&settling(0.03)).plan(&w, &mut rng(seed)), paper);
            assert!(paper.norm() >= 0.2 - 1e-12);
        }
    }

    #[test]
    fn settle_is_validated() {
        for bad in [-0.1, 1.5, f64::NAN] {
            let msg = Pso::new(&settling(bad)).unwrap_err().to_string();
            assert!(msg.contains("pso.settle"), "{msg}");
        }
        // Configs written before the field existed read as the paper's rule.
        let mut json = serde_json::to_value(PsoParams::default()).unwrap();
        json.as_object_mut().unwrap().remove("settle");
        assert_eq!(
            serde_json::from_value::<PsoParams>(json).unwrap().settle,
            0.0
        );
    }

    /// Ten seeded random starts, 300 plans (30 s). The fleet-level criterion is SPEC §7's
    /// convergence test (|D_T − d_p| ≤ 0.1, |D_I − d_ij| ≤ 0.1; observed here within 0.03 and
    /// 0.07). Per agent, the dead-band is what stops the fleet, and it admits any state with
    /// Λ_i(0) < Λ_min: a target error up to √(Λ_min/ρ) = 0.141 m and a pair error up to
    /// √Λ_min = 0.316 m. Over 20 seeds the worst agent ended 0.118 m off the ring and the worst
    /// pair 0.219 m off d_ij (perfect tracking), so per agent the asserted bounds are the
    /// dead-band's 0.141 m and 0.25 m rather than 0.1 and 0.2.
    fn assert_converged(tracking: Tracking) {
        let cfg = config();
        let p = pso(&cfg);
        let dead_band_e = (cfg.cost.lambda_min / cfg.cost.rho).sqrt();
        for seed in 0..10 {
            let out = run(&p, &cfg, &starts(3, seed), 300, tracking, seed);
            let e = out.target_errors();
            let d = out.pair_distances();
            let d_t = out.pos.iter().map(|p| p.norm()).sum::<f64>() / 3.0;
            let d_i = d.iter().sum::<f64>() / 3.0;
            let ctx = format!("seed {seed}: {:?}", out.pos);
            assert!((d_t - D_P).abs() <= 0.05, "D_T = {d_t}, {ctx}");
            assert!((d_i - d_ij3()).abs() <= 0.1, "D_I = {d_i}, {ctx}");
            assert!(e.iter().all(|&e| e < dead_band_e), "{e:?}, {ctx}");
            assert!(
                d.iter().all(|&d| (d - d_ij3()).abs() < 0.25),
                "{d:?}, {ctx}"
            );
            assert!(out.min_pair > 0.5, "min distance {}, {ctx}", out.min_pair);
            assert!(out.in_dead_band.iter().all(|&b| b), "{ctx}");
        }
    }

    #[test]
    fn closed_loop_three_agents_perfect_tracking() {
        assert_converged(Tracking::Perfect);
    }

    #[test]
    fn closed_loop_three_agents_position_loop() {
        // The eq. 20 position loop on a point mass: the fleet stops on entering the dead-band
        // (SPEC §9: D_T = 1.895 ± 0.007 m, D_I = 3.268 ± 0.015 m at 30 s).
        assert_converged(PD);
    }

    #[test]
    #[ignore = "timing, run with --ignored --nocapture in release"]
    fn timing() {
        let cfg = config();
        let p = pso(&cfg);
        let far = view(
            v(4.0, 3.0),
            vec![
                neighbour(v(1.0, 0.8), d_ij3(), true),
                neighbour(v(-2.0, 1.5), d_ij3(), true),
            ],
        );
        for (name, w) in [
            ("far (box corner)", far),
            ("near (interior)", pulled_view()),
        ] {
            let mut r = rng(1);
            // Best of 20 batches: the machine is shared, the minimum is the planner's own cost.
            let mut best = f64::INFINITY;
            let mut acc = 0.0;
            for _ in 0..20 {
                let t = std::time::Instant::now();
                for _ in 0..1000 {
                    acc += p.plan(&w, &mut r).x;
                }
                best = best.min(t.elapsed().as_secs_f64() * 1e3);
            }
            println!("PSO {name}: {best:.1} µs/plan (80 × 30, 2 neighbours) [{acc:.1}]");
        }
    }

    #[test]
    #[ignore = "statistics over 20 seeds, run with --ignored --nocapture"]
    fn closed_loop_statistics() {
        let cfg = config();
        let p = pso(&cfg);
        for tracking in [Tracking::Perfect, PD] {
            let mut worst_e: f64 = 0.0;
            let mut worst_pair: f64 = 0.0;
            let mut min_pair = f64::INFINITY;
            let (mut d_t, mut d_i) = (Vec::new(), Vec::new());
            for seed in 0..20 {
                let out = run(&p, &cfg, &starts(3, seed), 300, tracking, seed);
                let d = out.pair_distances();
                worst_e = out.target_errors().into_iter().fold(worst_e, f64::max);
                worst_pair = d
                    .iter()
                    .map(|x| (x - d_ij3()).abs())
                    .fold(worst_pair, f64::max);
                min_pair = min_pair.min(out.min_pair);
                d_t.push(out.pos.iter().map(|p| p.norm()).sum::<f64>() / 3.0);
                d_i.push(d.iter().sum::<f64>() / 3.0);
            }
            let stat = |x: &[f64]| {
                let m = x.iter().sum::<f64>() / x.len() as f64;
                let sd = (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
                format!("{m:.3} ± {sd:.3}")
            };
            println!(
                "{tracking:?}: D_T {} D_I {} worst |r − d_p| {worst_e:.3} worst |d − d_ij| \
                 {worst_pair:.3} min distance {min_pair:.2}",
                stat(&d_t),
                stat(&d_i)
            );
        }
    }
}
