//! The local cost Λ_i of eqs. 7, 8 and 13, the displacement bounds of eq. 11 and the dead-band
//! of the paper's algorithm box (SPEC §4).
//!
//! With y = x_i + h the candidate position,
//!
//! ```text
//! Λ_i(h) = ρ·φ(‖P_d − y‖ − d_p) + Σ_{j ∈ E_i} δ_j · a_ij(h) · φ(‖x_j − y‖ − d_ij)      (eq. 13)
//! a_ij(h) = 1 + exp((c − ‖x_j − y‖) / σ)                                               (eq. 8)
//! ```
//!
//! The observation is relative to x_i, so ‖P_d − y‖ = ‖to_target − h‖ and
//! ‖x_j − y‖ = ‖rel_pos_j − h‖. a_ij is evaluated at the candidate [SPEC §4 choice], so the
//! repulsion acts on the decision rather than on the current spacing. In planar mode every
//! distance is horizontal (z components ignored), so a target on the floor and drones at the
//! flight altitude still have a consistent ring geometry.
//!
//! Failed members (δ_j = 0) are dropped (eq. 13). With `failed_as_obstacle` they stay in the sum
//! as repulsion-only obstacles: `a_ij(h) · φ(min(0, ‖x_j − y‖ − 2c))`. The term is the paper's
//! own ingredients (a_ij, φ), is zero beyond 2c so a landed wreck far from the ring cannot keep a
//! healthy agent out of the dead-band, and grows steeply inside c where a_ij > 2.
//!
//! The PSO evaluates Λ_i thousands of times per plan, so [`CostModel`] extracts the terms once
//! (planar projection, range and δ filtering) into a fixed-size stack buffer; evaluating it does
//! not allocate.

use nalgebra::Vector3;

use super::LocalView;
use crate::params::{CostParams, Phi};

/// Neighbour terms a [`CostModel`] holds: the observation has at most 64 slots
/// (`neighbour_slots` ≤ 64). A hand-built view with more valid neighbours in range keeps the
/// nearest 64 (views list neighbours nearest first).
pub const MAX_TERMS: usize = 64;

#[derive(Debug, Clone, Copy, Default)]
struct Term {
    /// x_j − x_i, planar-projected.
    rel: Vector3<f64>,
    /// φ's zero: d_ij for a member, 2c for a failed member kept as an obstacle.
    desired: f64,
    /// Repulsion-only (hinge) term of a failed member.
    obstacle: bool,
}

/// Everything of Λ_i but the neighbour terms.
#[derive(Debug, Clone, Copy)]
struct Head {
    to_target: Vector3<f64>,
    target_distance: f64,
    rho: f64,
    phi: Phi,
    /// c/σ and 1/σ so that a_ij = 1 + exp(c/σ − ‖x_j − y‖/σ) costs one multiply.
    c_over_sigma: f64,
    inv_sigma: f64,
    planar: bool,
}

/// Λ_i for one agent's view, ready to evaluate at many candidates h.
#[derive(Debug, Clone)]
pub struct CostModel {
    head: Head,
    len: usize,
    terms: [Term; MAX_TERMS],
    order: Option<OrderGuard>,
}

/// The order guard of the PSO's `keep_order` option [SPEC §10 choice, docs/SCALING.md]: ring
/// neighbours may not swap places around the target (the n = 6 tangles, where two index
/// neighbours pass each other on the approach and the ring settles with E_F ≈ 0.55 m).
///
/// Agent i may move at most half-way, less a margin, towards the ray (from the target) of a
/// neighbour that bounds it, so two agents that both keep to their half of a gap cannot cross
/// in one period. Which neighbours bound it:
/// - i sees exactly two ring neighbours (the alive neighbours of least d_ij) and lies between
///   them, on the shorter arc: those two. Between is where a ring triple belongs whichever way
///   the ring turns (a mirrored ring is as good a formation), and the numbering of the starts
///   by angle puts every triple there at the start. An agent that is not between its ring
///   neighbours (after a switching target jumps outside the ring, say) is not guarded, so it
///   can get there.
/// - otherwise (a ring neighbour out of range, or failed): every alive neighbour in view, the
///   nearest on each side. The starts' numbering makes their order the formation's as well.
///
/// The margin keeps gaps from closing to nothing, where a tracking error or f32 rounding would
/// decide the order: an agent closer in angle than the margin is sent back out to it, and one
/// squeezed between two neighbours to the middle of its gap.
///
/// The guard is the sector from `lo` anticlockwise to `hi` (unit vectors from the target, width
/// < π): a candidate outside it costs [`ORDER_PENALTY`] plus a slope on its distance past the
/// sector's edge, so the swarm still has a direction back. The dead-band test reads Λ_i(0)
/// without it.
#[derive(Debug, Clone, Copy)]
struct OrderGuard {
    /// x_i − P_d, planar.
    from_target: [f64; 2],
    lo: [f64; 2],
    hi: [f64; 2],
    /// The sector's bisector.
    mid: [f64; 2],
}

/// What leaving the order sector costs: above what one move can gain on Λ_i (a 0.4 m step
/// changes the target term by at most 2ρ·e·0.4, ~10² for a start 7 m out at n ≤ 6 and ~180 at
/// n = 192, whose starts are up to 44 m inside the ring), so a guarded agent takes any move
/// inside the sector first. On far larger rings (n ≳ 1000, starts ~280 m inside the ring) the
/// first moves of the approach can outweigh it.
pub const ORDER_PENALTY: f64 = 1e3;

/// The least arc (m) the guard keeps between an agent's ray and a neighbour's, at the agent's
/// own radius or the ring's (d_p), whichever is smaller: 0.1 m is 3° on the n = 6 ring and a
/// twentieth of the ring spacing at any n.
const ORDER_MIN_ARC: f64 = 0.1;

/// How far past the sector's edge (m) is still inside: a nanometre, so that a sector narrowed
/// to one ray keeps that ray despite rounding.
const ORDER_SLACK: f64 = 1e-9;

/// Below this distance from the target (share of d_p) an agent's angle is not defined.
const ORDER_MIN_RADIUS: f64 = 1e-6;

impl OrderGuard {
    /// The guard of a model's view: its head and neighbour terms, so that the guard sees
    /// exactly the neighbours the cost does (in range, finite, members rather than obstacles).
    fn new(head: &Head, terms: &[Term]) -> Option<Self> {
        use std::f64::consts::{FRAC_PI_2, TAU};
        let p = [-head.to_target.x, -head.to_target.y];
        let r = p[0].hypot(p[1]);
        let d_p = head.target_distance;
        if !(r >= ORDER_MIN_RADIUS * d_p && r.is_finite() && d_p > 0.0) {
            return None;
        }
        let theta = p[1].atan2(p[0]);
        // Anticlockwise angle from i to a neighbour, in [0, 2π).
        let ccw = |t: &Term| {
            let q = [p[0] + t.rel.x, p[1] + t.rel.y];
            let a = (q[1].atan2(q[0]) - theta).rem_euclid(TAU);
            (a.is_finite() && q[0].hypot(q[1]) >= ORDER_MIN_RADIUS * d_p).then_some(a)
        };
        let alive = || terms.iter().filter(|t| !t.obstacle);
        // The ring neighbours: the alive neighbours of least d_ij.
        let least = alive().map(|t| t.desired).fold(f64::INFINITY, f64::min);
        let mut ring = alive().filter(|t| t.desired <= least * (1.0 + 1e-4));
        let (ahead, behind) = match (ring.next(), ring.next(), ring.next()) {
            (Some(j), Some(k), None) => {
                let (Some(a), Some(b)) = (ccw(j), ccw(k)) else {
                    return None;
                };
                let (a, b) = (a.min(b), a.max(b));
                // Between them: the arc from b through i to a is the shorter one (0.2 rad of
                // slack for n = 4, whose ring neighbours are exactly half a turn apart).
                if b - a < std::f64::consts::PI - 0.2 {
                    return None;
                }
                (a, TAU - b)
            }
            _ => {
                let (mut ahead, mut behind) = (f64::INFINITY, f64::INFINITY);
                for a in alive().filter_map(ccw) {
                    ahead = ahead.min(a);
                    behind = behind.min(TAU - a);
                }
                if !ahead.is_finite() {
                    return None;
                }
                (ahead, behind)
            }
        };
        let margin = (ORDER_MIN_ARC / r.min(d_p)).min(FRAC_PI_2);
        let (mut lo, mut hi) = (
            theta - 0.5 * (behind - margin),
            theta + 0.5 * (ahead - margin),
        );
        if lo > hi {
            // Squeezed: the middle of the gap.
            let m = 0.5 * (lo + hi);
            (lo, hi) = (m, m);
        }
        let unit = |t: f64| [t.cos(), t.sin()];
        Some(Self {
            from_target: p,
            lo: unit(lo),
            hi: unit(hi),
            mid: unit(0.5 * (lo + hi)),
        })
    }

    /// The penalty of candidate h (planar part): 0 inside the sector.
    #[inline]
    fn penalty(&self, hx: f64, hy: f64) -> f64 {
        let w = [self.from_target[0] + hx, self.from_target[1] + hy];
        let cross = |a: &[f64; 2], b: &[f64; 2]| a[0] * b[1] - a[1] * b[0];
        // Distances (m) past the sector's two edges; the half-plane behind the bisector is out
        // too (it matters for a sector narrowed to one ray).
        let past = (-cross(&self.lo, &w))
            .max(-cross(&w, &self.hi))
            .max(-(self.mid[0] * w[0] + self.mid[1] * w[1]));
        if past > ORDER_SLACK {
            ORDER_PENALTY * (1.0 + past)
        } else {
            0.0
        }
    }
}

impl Head {
    fn new(view: &LocalView, cost: &CostParams, planar: bool) -> Self {
        Self {
            to_target: project(&view.to_target, planar),
            target_distance: view.target_distance,
            rho: cost.rho,
            phi: cost.phi,
            c_over_sigma: cost.c / cost.sigma,
            inv_sigma: 1.0 / cost.sigma,
            planar,
        }
    }

    /// Λ_i(h) (eq. 13) over `terms`, for h on the planned axes only (D = 2 in planar
    /// planning, 3 otherwise).
    #[inline]
    fn eval_axes<const D: usize>(&self, terms: impl Iterator<Item = Term>, h: &[f64; D]) -> f64 {
        let dist = |v: &Vector3<f64>| {
            let mut s2 = 0.0;
            for k in 0..D {
                let e = v[k] - h[k];
                s2 += e * e;
            }
            s2.sqrt()
        };
        let mut total = self.rho * self.phi.eval(dist(&self.to_target) - self.target_distance);
        for t in terms {
            let d = dist(&t.rel);
            // Eq. 8 at the candidate position.
            let a = 1.0 + exp(self.c_over_sigma - d * self.inv_sigma);
            let e = d - t.desired;
            total += if t.obstacle {
                a * self.phi.eval(e.min(0.0))
            } else {
                a * self.phi.eval(e)
            };
        }
        total
    }
}

/// The neighbours of a view that enter Λ_i, as terms, at most [`MAX_TERMS`] (eq. 1, 13).
fn kept_terms<'a>(
    view: &'a LocalView,
    cost: &'a CostParams,
    planar: bool,
) -> impl Iterator<Item = Term> + 'a {
    let range2 = cost.neighbour_range * cost.neighbour_range;
    view.neighbours
        .iter()
        .filter_map(move |n| {
            let rel = project(&n.rel_pos, planar);
            // Eq. 1: E_i holds only neighbours within l. The observation builder already
            // filters, but a hand-built view may not. NaN positions are dropped too.
            let r2 = rel.norm_squared();
            if r2.is_nan() || r2 > range2 {
                return None;
            }
            if n.alive {
                Some(Term {
                    rel,
                    desired: n.desired,
                    obstacle: false,
                })
            } else if cost.failed_as_obstacle {
                Some(Term {
                    rel,
                    desired: 2.0 * cost.c,
                    obstacle: true,
                })
            } else {
                // Eq. 13: δ_j = 0 removes the failed member.
                None
            }
        })
        .take(MAX_TERMS)
}

/// 2^(j/32), j = 0..32, for [`exp`].
const EXP2_TABLE: [f64; 32] = [
    1.0,
    1.0218971486541166,
    1.0442737824274138,
    1.0671404006768237,
    1.0905077326652577,
    1.1143867425958924,
    1.1387886347566916,
    1.1637248587775775,
    1.189207115002721,
    1.215247359980469,
    1.241857812073484,
    1.2690509571917332,
    1.2968395546510096,
    1.3252366431597413,
    1.3542555469368927,
    1.383909881963832,
    std::f64::consts::SQRT_2,
    1.4451808069770467,
    1.4768261459394993,
    1.5091644275934228,
    1.5422108254079407,
    1.5759808451078865,
    1.6104903319492543,
    1.645755478153965,
    1.681792830507429,
    1.718619298122478,
    1.7562521603732995,
    1.7947090750031072,
    1.8340080864093424,
    1.8741676341103,
    1.9152065613971474,
    1.9571441241754002,
];

/// e^x to ~1e-15 relative. The repulsion weight of eq. 8 needs one exponential per neighbour
/// per candidate, and the libm call was a large share of a PSO plan; this form (a 32-entry
/// table and a short polynomial) inlines and saves about 10 % of a plan. Arguments are clamped
/// to ±700 (a weight of e^700 is already decisive, and the result stays finite).
#[inline]
pub(crate) fn exp(x: f64) -> f64 {
    // x = (32m + j)·ln2/32 + r with |r| ≤ ln2/64; e^x = 2^m · 2^(j/32) · e^r.
    // INV_L = 32/ln2; L_HI = ln2/32 cut to a 32-bit mantissa, so k·L_HI is exact; L_LO the rest.
    const INV_L: f64 = 46.16624130844683;
    const L_HI: f64 = 0.02166084938653512;
    const L_LO: f64 = 5.9631716539705866e-12;
    // Adding and subtracting 1.5·2⁵² rounds to the nearest integer without a libm call
    // (`round` is one on baseline x86-64); the low mantissa bits then hold k.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    let x = x.clamp(-700.0, 700.0);
    let shifted = x * INV_L + SHIFT;
    let k = shifted - SHIFT;
    let r = (x - k * L_HI) - k * L_LO;
    // Taylor to r⁵ (the remainder r⁶/720 < 2.2e-15 for |r| ≤ ln2/64), in Estrin's form:
    // three short chains instead of one of depth ten.
    let r2 = r * r;
    let p = (1.0 + r) + r2 * ((0.5 + r * (1.0 / 6.0)) + r2 * (1.0 / 24.0 + r * (1.0 / 120.0)));
    // The low 32 bits of the shifted mantissa are k in two's complement (|k| < 2³¹).
    let k = i64::from(shifted.to_bits() as u32 as i32);
    let m = k >> 5; // floor(k/32); |m| ≤ 1010, so 2^m is a normal number
    let scale = f64::from_bits(((m + 1023) as u64) << 52);
    EXP2_TABLE[(k & 31) as usize] * scale * p
}

/// Drop z in planar mode: distances are horizontal there (SPEC §4).
#[inline]
pub(crate) fn project(v: &Vector3<f64>, planar: bool) -> Vector3<f64> {
    if planar {
        Vector3::new(v.x, v.y, 0.0)
    } else {
        *v
    }
}

impl CostModel {
    pub fn new(view: &LocalView, cost: &CostParams, planar: bool) -> Self {
        let mut terms = [Term::default(); MAX_TERMS];
        let mut len = 0;
        for t in kept_terms(view, cost, planar) {
            terms[len] = t;
            len += 1;
        }
        Self {
            head: Head::new(view, cost, planar),
            len,
            terms,
            order: None,
        }
    }

    /// Add the order guard ([`OrderGuard`]) when the view has one: agent i not on the target,
    /// and a member among the neighbour terms.
    pub fn with_order_guard(mut self) -> Self {
        self.order = OrderGuard::new(&self.head, &self.terms[..self.len]);
        self
    }

    /// Whether the order guard is on for this view.
    pub fn guarded(&self) -> bool {
        self.order.is_some()
    }

    /// The order guard's penalty at h (0 without a guard): [`CostModel::eval`] is
    /// [`CostModel::eval_unguarded`] plus this.
    pub fn guard_penalty(&self, h: &Vector3<f64>) -> f64 {
        self.order.as_ref().map_or(0.0, |g| g.penalty(h.x, h.y))
    }

    /// Λ_i(h) of eq. 13 alone, without the order guard's penalty: the dead-band's test.
    pub fn eval_unguarded(&self, h: &Vector3<f64>) -> f64 {
        let terms = self.terms[..self.len].iter().copied();
        if self.head.planar {
            self.head.eval_axes(terms, &[h.x, h.y])
        } else {
            self.head.eval_axes(terms, &[h.x, h.y, h.z])
        }
    }

    /// Number of neighbour terms in the sum (alive members plus kept obstacles).
    pub fn terms(&self) -> usize {
        self.len
    }

    /// Λ_i(h) (eq. 13).
    #[inline]
    pub fn eval(&self, h: &Vector3<f64>) -> f64 {
        // The model's vectors are already projected, so planar planning reads x and y only.
        if self.head.planar {
            self.eval_axes(&[h.x, h.y])
        } else {
            self.eval_axes(&[h.x, h.y, h.z])
        }
    }

    /// Λ_i(h) (eq. 13) for h given on the planned axes only (D = 2 in planar planning, 3
    /// otherwise), without building or projecting vectors: the PSO's inner loop.
    #[inline]
    pub fn eval_axes<const D: usize>(&self, h: &[f64; D]) -> f64 {
        let total = self
            .head
            .eval_axes(self.terms[..self.len].iter().copied(), h);
        match &self.order {
            Some(g) => total + g.penalty(h[0], h[1]),
            None => total,
        }
    }

    /// Λ_i of four candidates at once, one per SIMD lane (the PSO evaluates its swarm this
    /// way): the same sum as [`CostModel::eval_axes`], with the vectorised exponential.
    #[inline]
    pub fn eval_axes4<const D: usize>(&self, h: &[[f64; D]; 4]) -> [f64; 4] {
        use wide::{f64x4 as F, CmpLt};
        let hx: [F; D] = std::array::from_fn(|k| F::new([h[0][k], h[1][k], h[2][k], h[3][k]]));
        let dist = |v: &Vector3<f64>| {
            let mut s2 = F::ZERO;
            for k in 0..D {
                let e = F::splat(v[k]) - hx[k];
                s2 += e * e;
            }
            s2.sqrt()
        };
        let phi = |e: F| match self.head.phi {
            Phi::Square => e * e,
            Phi::Abs => e.abs(),
        };
        let mut total = F::splat(self.head.rho)
            * phi(dist(&self.head.to_target) - F::splat(self.head.target_distance));
        for t in &self.terms[..self.len] {
            let d = dist(&t.rel);
            // Eq. 8 at the candidate position.
            let a = F::ONE
                + (F::splat(self.head.c_over_sigma) - d * F::splat(self.head.inv_sigma)).exp();
            let e = d - F::splat(t.desired);
            total += if t.obstacle {
                a * phi(e.cmp_lt(F::ZERO).blend(e, F::ZERO))
            } else {
                a * phi(e)
            };
        }
        if let Some(g) = &self.order {
            // The scalar penalty's operations on four lanes, without its branch (about half
            // of a swarm's candidates are outside the sector mid-flight, at random).
            let sp = F::splat;
            let w = [sp(g.from_target[0]) + hx[0], sp(g.from_target[1]) + hx[1]];
            // a × w for a unit vector a; −(w × hi) is hi × w.
            let cross = |a: &[f64; 2]| sp(a[0]) * w[1] - sp(a[1]) * w[0];
            let past = (-cross(&g.lo))
                .max(cross(&g.hi))
                .max(-(sp(g.mid[0]) * w[0] + sp(g.mid[1]) * w[1]));
            let pen = sp(ORDER_PENALTY) * (F::ONE + past);
            total += sp(ORDER_SLACK).cmp_lt(past).blend(pen, F::ZERO);
        }
        total.to_array()
    }
}

/// Λ_i(h) of eq. 13 for one candidate h. Build a [`CostModel`] to evaluate many candidates.
/// The same sum as the model's, without building one (the observation needs Λ_i(0) of every
/// agent every step, and filling the model's term array cost more than the sum).
pub fn local_cost(view: &LocalView, h: &Vector3<f64>, cost: &CostParams, planar: bool) -> f64 {
    let head = Head::new(view, cost, planar);
    let terms = kept_terms(view, cost, planar);
    if planar {
        head.eval_axes(terms, &[h.x, h.y])
    } else {
        head.eval_axes(terms, &[h.x, h.y, h.z])
    }
}

/// The dead-band of the paper's algorithm box: Λ_i(0) < Λ_min ⇒ h* = 0. Without it the forced
/// minimum step ‖h‖ ≥ h_min would keep a converged fleet circling the ring (SPEC §9).
pub fn in_dead_band(view: &LocalView, cost: &CostParams, planar: bool) -> bool {
    local_cost(view, &Vector3::zeros(), cost, planar) < cost.lambda_min
}

/// The floor of an unbounded search: every h_z down to −h_max is allowed.
pub const NO_FLOOR: f64 = f64::NEG_INFINITY;

/// Per-axis box ±h_box (eq. 11); z = 0 in planar mode; NaN components become 0 so a bad
/// candidate can never leave the planner. Planar only: 3-D bounds are [`bound3`]'s.
#[inline]
fn clip_box(h: &Vector3<f64>, h_box: f64) -> Vector3<f64> {
    let c = |x: f64| {
        if x.is_nan() {
            0.0
        } else {
            x.clamp(-h_box, h_box)
        }
    };
    Vector3::new(c(h.x), c(h.y), 0.0)
}

/// The displacement bounds of eq. 11 [handling: SPEC §4 choice]. First the per-axis box
/// |h_x|, |h_y| ≤ h_box (in 3-D planning h_z is bounded by the norm cap only, |h_z| ≤ h_max, and
/// from below by `floor`, see [`bound3`]); then the norm into [h_min, h_max]: a nonzero h
/// shorter than h_min is scaled up to h_min, one longer than h_max down to h_max, and exactly 0
/// stays 0 (the dead-band's answer). Scaling down never leaves the box; scaling up can only when
/// h_min > h_box, and then the box is re-applied and wins, because the box is the action space.
/// `floor` is the lowest h_z (3-D planning's floor clearance, [`super::Floor`]; [`NO_FLOOR`]
/// for none); planar planning ignores it.
pub fn clamp_displacement(
    h: &Vector3<f64>,
    cost: &CostParams,
    planar: bool,
    floor: f64,
) -> Vector3<f64> {
    if planar {
        let [x, y] = clamp_axes(&[h.x, h.y], cost, floor);
        Vector3::new(x, y, 0.0)
    } else {
        Vector3::from(clamp_axes(&[h.x, h.y, h.z], cost, floor))
    }
}

/// [`clamp_displacement`] on the planned axes only (D = 2 planar, 3 otherwise; `floor` only
/// applies to the third).
#[inline]
pub fn clamp_axes<const D: usize>(h: &[f64; D], cost: &CostParams, floor: f64) -> [f64; D] {
    if D == 3 {
        let v: [f64; 3] = std::array::from_fn(|k| if k < D { h[k] } else { 0.0 });
        let b = bound3(&v, cost.h_box, cost.h_min, cost.h_max, floor);
        return std::array::from_fn(|k| b[k]);
    }
    let hb = cost.h_box;
    let clip = |v: &[f64; D]| v.map(|x| if x.is_nan() { 0.0 } else { x.clamp(-hb, hb) });
    let v = clip(h);
    // Compared squared: the common in-bounds case needs no square root.
    let n2 = v.iter().map(|x| x * x).sum::<f64>();
    if n2 == 0.0 {
        v
    } else if n2 < cost.h_min * cost.h_min {
        let k = cost.h_min / n2.sqrt();
        clip(&v.map(|x| x * k))
    } else if n2 > cost.h_max * cost.h_max {
        let k = cost.h_max / n2.sqrt();
        v.map(|x| x * k)
    } else {
        v
    }
}

/// The eq. 11 region in 3-D planning [SPEC §4 choice]: |h_x|, |h_y| ≤ `h_box`, h_z in
/// [max(floor, −h_max), h_max] (the norm cap is h_z's only bound besides the floor, so the cap
/// binds: the box alone would allow 0.4·√3 = 0.69 m), then the norm into [h_min, h_max] as in
/// [`clamp_axes`], exactly 0 staying 0. Where scaling the norm would take h_z past the floor,
/// h_z stays on the floor and the horizontal part takes the rest of the norm (re-boxed). A floor
/// above h_max (an agent far below its clearance) climbs by h_max. NaN components become 0.
pub fn bound3(h: &[f64; 3], h_box: f64, h_min: f64, h_max: f64, floor: f64) -> [f64; 3] {
    let z_lo = if floor.is_nan() {
        -h_max
    } else {
        floor.clamp(-h_max, h_max)
    };
    let nan0 = |x: f64| if x.is_nan() { 0.0 } else { x };
    let clip = |v: [f64; 3]| {
        [
            nan0(v[0]).clamp(-h_box, h_box),
            nan0(v[1]).clamp(-h_box, h_box),
            nan0(v[2]).clamp(z_lo, h_max),
        ]
    };
    let v = clip(*h);
    let n2 = v.iter().map(|x| x * x).sum::<f64>();
    let norm = if n2 == 0.0 {
        return v;
    } else if n2 < h_min * h_min {
        h_min
    } else if n2 > h_max * h_max {
        h_max
    } else {
        return v;
    };
    let k = norm / n2.sqrt();
    let z = v[2] * k;
    if z >= z_lo {
        return clip([v[0] * k, v[1] * k, z]);
    }
    // Scaled, h_z would pass the floor: it stays there, the horizontal part takes the rest.
    let xy = v[0].hypot(v[1]);
    if xy == 0.0 {
        return [0.0, 0.0, z_lo];
    }
    let kxy = (norm * norm - z_lo * z_lo).max(0.0).sqrt() / xy;
    clip([v[0] * kxy, v[1] * kxy, z_lo])
}

/// Eq. 11 without the h_min floor: the box and the h_max cap (in 3-D, [`bound3`] with h_min = 0
/// and the floor clearance `floor`). For the baselines (APF, MPC), whose displacement shrinks
/// smoothly as they converge; a forced minimum step would make them overshoot and circle
/// instead of settling.
pub fn cap_displacement(
    h: &Vector3<f64>,
    cost: &CostParams,
    planar: bool,
    floor: f64,
) -> Vector3<f64> {
    if !planar {
        return Vector3::from(bound3(&[h.x, h.y, h.z], cost.h_box, 0.0, cost.h_max, floor));
    }
    let v = clip_box(h, cost.h_box);
    let n = v.norm();
    if n > cost.h_max {
        v * (cost.h_max / n)
    } else {
        v
    }
}

/// Shared fixtures for the planner tests: hand-built views and a small closed-loop fleet
/// simulation (point masses, synchronous snapshots as in eq. 6).
#[cfg(test)]
pub(crate) mod testkit {
    use nalgebra::Vector3;
    use rand::RngExt;

    use crate::params::CostParams;
    use crate::planner::{apf, mpc, pso, LocalView, Neighbour, Planner, PlannerConfig};
    use crate::rng::Rng;
    use rand::SeedableRng;

    pub const D_P: f64 = 1.9;

    /// d_ij of three agents on the ring: the chord 2·d_p·sin(π/3) ≈ 3.291 m (SPEC §4).
    pub fn d_ij3() -> f64 {
        2.0 * D_P * (std::f64::consts::PI / 3.0).sin()
    }

    pub fn config() -> PlannerConfig {
        PlannerConfig {
            cost: CostParams::default(),
            planar: true,
            plan_dt: 0.1,
            pso: pso::PsoParams::default(),
            apf: apf::ApfParams::default(),
            mpc: mpc::MpcParams::default(),
            loop_gains: [4.0, 3.2],
            floor: None,
        }
    }

    pub fn v(x: f64, y: f64) -> Vector3<f64> {
        Vector3::new(x, y, 0.0)
    }

    pub fn neighbour(rel_pos: Vector3<f64>, desired: f64, alive: bool) -> Neighbour {
        Neighbour {
            rel_pos,
            rel_vel: Vector3::zeros(),
            desired,
            alive,
        }
    }

    /// An agent at rest with the given target offset and neighbours.
    pub fn view(to_target: Vector3<f64>, neighbours: Vec<Neighbour>) -> LocalView {
        LocalView {
            to_target,
            velocity: Vector3::zeros(),
            target_velocity: Vector3::zeros(),
            target_distance: D_P,
            last_h: Vector3::zeros(),
            neighbours,
        }
    }

    pub fn rng(seed: u64) -> Rng {
        Rng::seed_from_u64(seed)
    }

    /// How a drone follows its reference Y = x + h over one planning period τ.
    #[derive(Debug, Clone, Copy)]
    pub enum Tracking {
        /// x ← x + h, v = h/τ.
        Perfect,
        /// The position loop of eq. 20 on a point mass, p̈ = K_p (Y − p) − K_v ṗ, |p̈| ≤ a_max,
        /// integrated at 5 ms with Y held for τ (SPEC §3 gains: K_p = 4, K_v = 3.2).
        Pd { kp: f64, kv: f64, a_max: f64 },
    }

    /// SPEC §3's loop; a_max ≈ g·tan 20°, the horizontal acceleration the tilt limit allows.
    pub const PD: Tracking = Tracking::Pd {
        kp: 4.0,
        kv: 3.2,
        a_max: 3.5,
    };

    /// What a closed-loop run ended with.
    #[derive(Debug, Clone)]
    pub struct Outcome {
        pub pos: Vec<Vector3<f64>>,
        /// Minimum pairwise distance over the whole run, m.
        pub min_pair: f64,
        pub in_dead_band: Vec<bool>,
        /// The last plan's displacements, m.
        pub last_h: Vec<Vector3<f64>>,
    }

    impl Outcome {
        pub fn target_errors(&self) -> Vec<f64> {
            self.pos.iter().map(|p| (p.norm() - D_P).abs()).collect()
        }
        pub fn pair_distances(&self) -> Vec<f64> {
            let mut d = Vec::new();
            for i in 0..self.pos.len() {
                for j in (i + 1)..self.pos.len() {
                    d.push((self.pos[i] - self.pos[j]).norm());
                }
            }
            d
        }
    }

    /// A closed-loop run's fleet metrics (SPEC §7) and worst per-agent errors.
    #[derive(Debug, Clone)]
    pub struct Summary {
        /// D_T − d_p and D_I − d_ij.
        pub d_t_err: f64,
        pub d_i_err: f64,
        pub worst_target: f64,
        pub worst_pair: f64,
        pub min_pair: f64,
        pub all_in_dead_band: bool,
        /// Largest ‖h‖ of the last plan, m (0 when the fleet is at rest).
        pub last_step: f64,
    }

    impl Outcome {
        pub fn summary(&self) -> Summary {
            let d = self.pair_distances();
            let n = self.pos.len() as f64;
            Summary {
                d_t_err: self.pos.iter().map(|p| p.norm()).sum::<f64>() / n - D_P,
                d_i_err: d.iter().sum::<f64>() / d.len() as f64 - d_ij3(),
                worst_target: self.target_errors().into_iter().fold(0.0, f64::max),
                worst_pair: d.iter().map(|x| (x - d_ij3()).abs()).fold(0.0, f64::max),
                min_pair: self.min_pair,
                all_in_dead_band: self.in_dead_band.iter().all(|&b| b),
                last_step: self.last_h.iter().map(|h| h.norm()).fold(0.0, f64::max),
            }
        }
    }

    impl std::fmt::Display for Summary {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(
                f,
                "D_T−d_p {:+.3} D_I−d_ij {:+.3} worst |r−d_p| {:.3} worst |d−d_ij| {:.3} \
                 min pair {:.2} dead-band {} last step {:.1e}",
                self.d_t_err,
                self.d_i_err,
                self.worst_target,
                self.worst_pair,
                self.min_pair,
                self.all_in_dead_band,
                self.last_step
            )
        }
    }

    /// Uniform starts in [−5, 5]² with at least 1 m between drones (SPEC §6).
    pub fn starts(n: usize, seed: u64) -> Vec<Vector3<f64>> {
        let mut r = rng(seed ^ 0x5EED);
        let mut out: Vec<Vector3<f64>> = Vec::new();
        while out.len() < n {
            let p = v(
                10.0 * r.random::<f64>() - 5.0,
                10.0 * r.random::<f64>() - 5.0,
            );
            if out.iter().all(|q| (p - q).norm() >= 1.0) {
                out.push(p);
            }
        }
        out
    }

    fn view_of(
        i: usize,
        pos: &[Vector3<f64>],
        vel: &[Vector3<f64>],
        last_h: &[Vector3<f64>],
        cfg: &PlannerConfig,
    ) -> LocalView {
        let mut neighbours: Vec<Neighbour> = (0..pos.len())
            .filter(|&j| j != i && (pos[j] - pos[i]).norm() <= cfg.cost.neighbour_range)
            .map(|j| Neighbour {
                rel_pos: pos[j] - pos[i],
                rel_vel: vel[j] - vel[i],
                desired: d_ij3(),
                alive: true,
            })
            .collect();
        neighbours.sort_by(|a, b| a.rel_pos.norm().total_cmp(&b.rel_pos.norm()));
        LocalView {
            to_target: -pos[i],
            velocity: vel[i],
            target_velocity: Vector3::zeros(),
            target_distance: D_P,
            last_h: last_h[i],
            neighbours,
        }
    }

    /// Three agents around a fixed target at the origin, `plans` synchronous plans.
    pub fn run(
        planner: &dyn Planner,
        cfg: &PlannerConfig,
        start: &[Vector3<f64>],
        plans: usize,
        tracking: Tracking,
        seed: u64,
    ) -> Outcome {
        let n = start.len();
        let mut pos = start.to_vec();
        let mut vel = vec![Vector3::zeros(); n];
        let mut last_h = vec![Vector3::zeros(); n];
        let mut rngs: Vec<Rng> = (0..n as u64).map(|i| rng(seed * 1000 + i)).collect();
        let min_pair = |p: &[Vector3<f64>]| {
            let mut m = f64::INFINITY;
            for i in 0..n {
                for j in (i + 1)..n {
                    m = m.min((p[i] - p[j]).norm());
                }
            }
            m
        };
        let mut overall = min_pair(&pos);
        let dt = cfg.plan_dt;
        for _ in 0..plans {
            // One synchronous snapshot for every agent (eq. 6).
            let h: Vec<Vector3<f64>> = (0..n)
                .map(|i| planner.plan(&view_of(i, &pos, &vel, &last_h, cfg), &mut rngs[i]))
                .collect();
            for i in 0..n {
                match tracking {
                    Tracking::Perfect => {
                        pos[i] += h[i];
                        vel[i] = h[i] / dt;
                    }
                    Tracking::Pd { kp, kv, a_max } => {
                        let y = pos[i] + h[i];
                        let sub = 20;
                        let ds = dt / f64::from(sub);
                        for _ in 0..sub {
                            let mut a = kp * (y - pos[i]) - kv * vel[i];
                            if a.norm() > a_max {
                                a *= a_max / a.norm();
                            }
                            vel[i] += a * ds;
                            pos[i] += vel[i] * ds;
                        }
                    }
                }
                last_h[i] = h[i];
            }
            overall = overall.min(min_pair(&pos));
        }
        let in_dead_band = (0..n)
            .map(|i| {
                super::in_dead_band(&view_of(i, &pos, &vel, &last_h, cfg), &cfg.cost, cfg.planar)
            })
            .collect();
        Outcome {
            pos,
            min_pair: overall,
            in_dead_band,
            last_h,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testkit::{neighbour, rng, v, view, D_P};
    use super::*;
    use rand::RngExt;

    fn params() -> CostParams {
        CostParams::default()
    }

    #[test]
    fn fast_exp_matches_std() {
        let mut worst: f64 = 0.0;
        for i in -699_000..=699_000 {
            let x = f64::from(i) * 1e-3 + 1e-4;
            worst = worst.max((exp(x) / x.exp() - 1.0).abs());
        }
        assert!(worst < 1e-14, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e6) > 0.0 && exp(1e6).is_finite());
    }

    #[test]
    fn four_lane_cost_matches_one_lane() {
        let mut r = rng(5);
        for phi in [Phi::Square, Phi::Abs] {
            for obstacle in [false, true] {
                let cost = CostParams {
                    phi,
                    failed_as_obstacle: obstacle,
                    ..params()
                };
                let vw = view(
                    Vector3::new(2.5, -1.0, 0.0),
                    vec![
                        neighbour(Vector3::new(0.6, 0.3, 0.0), 3.29, true),
                        neighbour(Vector3::new(-1.0, 2.0, 0.0), 3.29, !obstacle),
                    ],
                );
                let m = CostModel::new(&vw, &cost, true);
                for _ in 0..200 {
                    let quad: [[f64; 2]; 4] =
                        std::array::from_fn(|_| [r.random::<f64>() - 0.5, r.random::<f64>() - 0.5]);
                    let four = m.eval_axes4(&quad);
                    for k in 0..4 {
                        let one = m.eval_axes(&quad[k]);
                        assert!(
                            (four[k] - one).abs() <= 1e-12 * one.max(1.0),
                            "{four:?} vs {one}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn cost_matches_hand_computation() {
        // ρ = 5, σ = 0.4, c = 0.5, φ = e², d_p = 1.9.
        // Target term: to_target − h = (3, 4) − (0.3, 0.4) = (2.7, 3.6), norm 4.5,
        //   e = 4.5 − 1.9 = 2.6, ρ·e² = 5 · 6.76 = 33.8.
        // Pair term: rel − h = (0.3, 2.4) − (0.3, 0.4) = (0, 2), norm 2, d_ij = 1.5,
        //   e = 0.5, φ = 0.25, a = 1 + exp((0.5 − 2)/0.4) = 1 + exp(−3.75) = 1.0235177459,
        //   a·φ = 0.2558794365.
        let w = view(v(3.0, 4.0), vec![neighbour(v(0.3, 2.4), 1.5, true)]);
        let h = v(0.3, 0.4);
        let expected = 33.8 + 0.25 * (1.0 + (-3.75f64).exp());
        assert!((local_cost(&w, &h, &params(), true) - expected).abs() < 1e-12);
        assert!((expected - 34.0558794365).abs() < 1e-9);
    }

    #[test]
    fn abs_phi_matches_hand_computation() {
        // Same geometry with φ = |e|: 5 · 2.6 + 1.0235177459 · 0.5.
        let mut p = params();
        p.phi = Phi::Abs;
        let w = view(v(3.0, 4.0), vec![neighbour(v(0.3, 2.4), 1.5, true)]);
        let expected = 13.0 + 0.5 * (1.0 + (-3.75f64).exp());
        assert!((local_cost(&w, &v(0.3, 0.4), &p, true) - expected).abs() < 1e-12);
    }

    #[test]
    fn repulsion_weight_is_evaluated_at_the_candidate() {
        // With a_ij at the current spacing ‖(0.3, 2.4)‖ = 2.4187 instead of the candidate's 2,
        // the pair term would be 0.25 · (1 + exp((0.5 − 2.4187)/0.4)) — a different number.
        let w = view(v(3.0, 4.0), vec![neighbour(v(0.3, 2.4), 1.5, true)]);
        let pair = local_cost(&w, &v(0.3, 0.4), &params(), true) - 33.8;
        let at_candidate = 0.25 * (1.0 + (-3.75f64).exp());
        let current = v(0.3, 2.4).norm();
        let at_current = 0.25 * (1.0 + ((0.5 - current) / 0.4).exp());
        assert!((pair - at_candidate).abs() < 1e-12);
        assert!((pair - at_current).abs() > 1e-3);
    }

    #[test]
    fn failed_member_is_dropped_unless_kept_as_obstacle() {
        let alive = neighbour(v(0.3, 2.4), 1.5, true);
        let failed = neighbour(v(0.5, 0.0), 1.5, false);
        let h = v(0.3, 0.4);
        let base = local_cost(&view(v(3.0, 4.0), vec![alive]), &h, &params(), true);
        let with_failed = view(v(3.0, 4.0), vec![failed, alive]);
        assert_eq!(local_cost(&with_failed, &h, &params(), true), base);

        // As an obstacle: ‖(0.5, 0) − (0.3, 0.4)‖ = √0.2 = 0.4472 < 2c = 1:
        //   a = 1 + exp((0.5 − 0.4472)/0.4), φ(0.4472 − 1) = 0.3056.
        let mut p = params();
        p.failed_as_obstacle = true;
        let d = 0.2f64.sqrt();
        let extra = (1.0 + ((0.5 - d) / 0.4).exp()) * (d - 1.0).powi(2);
        let got = local_cost(&with_failed, &h, &p, true);
        assert!((got - base - extra).abs() < 1e-12);
        // Beyond 2c a kept obstacle costs nothing.
        let far = view(
            v(3.0, 4.0),
            vec![neighbour(v(-1.0, 0.0), 1.5, false), alive],
        );
        assert_eq!(local_cost(&far, &h, &p, true), base);
    }

    #[test]
    fn neighbours_beyond_range_are_ignored() {
        let near = neighbour(v(0.3, 2.4), 1.5, true);
        let far = neighbour(v(6.0, 0.0), 1.5, true);
        let h = v(0.3, 0.4);
        let a = local_cost(&view(v(3.0, 4.0), vec![near]), &h, &params(), true);
        let b = local_cost(&view(v(3.0, 4.0), vec![near, far]), &h, &params(), true);
        assert_eq!(a, b);
    }

    #[test]
    fn planar_ignores_z() {
        let flat = view(v(3.0, 4.0), vec![neighbour(v(0.3, 2.4), 1.5, true)]);
        let mut tall = flat.clone();
        tall.to_target.z = -1.0;
        tall.neighbours[0].rel_pos.z = 0.7;
        let h = Vector3::new(0.3, 0.4, 0.25);
        let expected = local_cost(&flat, &v(0.3, 0.4), &params(), true);
        assert_eq!(local_cost(&tall, &h, &params(), true), expected);
        // In 3-D the z offsets count.
        assert!((local_cost(&tall, &h, &params(), false) - expected).abs() > 1e-3);
    }

    #[test]
    fn cost_is_non_negative() {
        let mut r = rng(1);
        let mut u = |s: f64| s * (2.0 * r.random::<f64>() - 1.0);
        for phi in [Phi::Square, Phi::Abs] {
            let mut p = params();
            p.phi = phi;
            p.failed_as_obstacle = true;
            for k in 0..2000 {
                let ns = (0..3)
                    .map(|j| {
                        neighbour(
                            Vector3::new(u(4.0), u(4.0), u(1.0)),
                            1.0 + u(1.0).abs(),
                            j != k % 3,
                        )
                    })
                    .collect();
                let w = view(Vector3::new(u(6.0), u(6.0), u(1.0)), ns);
                let h = Vector3::new(u(0.5), u(0.5), u(0.5));
                let c = local_cost(&w, &h, &p, k % 2 == 0);
                assert!(c >= 0.0 && c.is_finite(), "Λ = {c}");
            }
        }
    }

    #[test]
    fn bounds_box_and_norm() {
        let p = params();
        // Box: each axis to ±0.4, then the norm 0.566 is within [0.2, 0.7].
        let h = clamp_displacement(&v(1.0, -2.0), &p, true, NO_FLOOR);
        assert_eq!(h, v(0.4, -0.4));
        // Scaled up to h_min = 0.2 along its direction.
        let h = clamp_displacement(&v(0.03, 0.04), &p, true, NO_FLOOR);
        assert!((h - v(0.12, 0.16)).norm() < 1e-12);
        // Exactly zero stays zero (the dead-band's answer).
        assert_eq!(
            clamp_displacement(&Vector3::zeros(), &p, true, NO_FLOOR),
            Vector3::zeros()
        );
        // Inside the bounds: unchanged.
        assert_eq!(
            clamp_displacement(&v(0.3, 0.1), &p, true, NO_FLOOR),
            v(0.3, 0.1)
        );
        // 3-D: h_z is bounded by the norm cap only (SPEC §4), so h_max binds: (3, 3, 3) boxes
        // to (0.4, 0.4, 0.7), norm 0.906, scaled down to norm 0.7.
        let h = clamp_displacement(&Vector3::new(3.0, 3.0, 3.0), &p, false, NO_FLOOR);
        assert!((h.norm() - 0.7).abs() < 1e-12, "{h}");
        assert!((h.z / h.x - 0.7 / 0.4).abs() < 1e-12, "{h}");
        // Planar drops z.
        assert_eq!(
            clamp_displacement(&Vector3::new(0.3, 0.1, 0.2), &p, true, NO_FLOOR),
            v(0.3, 0.1)
        );
        // h_min beyond the box: the box wins.
        let mut big = params();
        big.h_min = 0.5;
        assert_eq!(
            clamp_displacement(&v(0.1, 0.0), &big, true, NO_FLOOR),
            v(0.4, 0.0)
        );
        // NaN never leaves.
        assert_eq!(
            clamp_displacement(&v(f64::NAN, 0.0), &p, true, NO_FLOOR),
            Vector3::zeros()
        );
    }

    #[test]
    fn bounds_in_3d_cap_the_norm_and_keep_the_floor() {
        let p = params();
        let c3 = |h: [f64; 3], floor: f64| clamp_displacement(&Vector3::from(h), &p, false, floor);
        let near = |a: Vector3<f64>, b: [f64; 3]| (a - Vector3::from(b)).norm() < 1e-12;
        // A vertical step reaches h_max, not the ±0.4 m box, up and down.
        assert!(near(c3([0.0, 0.0, 3.0], NO_FLOOR), [0.0, 0.0, 0.7]));
        assert!(near(c3([0.0, 0.0, -3.0], NO_FLOOR), [0.0, 0.0, -0.7]));
        // x and y keep the box.
        assert!(near(c3([3.0, 0.0, 0.1], NO_FLOOR), [0.4, 0.0, 0.1]));
        // The floor: h_z no lower than it, the rest unchanged while in bounds.
        assert!(near(c3([0.3, 0.0, -0.5], -0.1), [0.3, 0.0, -0.1]));
        // Scaling down would take h_z below a floor above 0: h_z stays on it and the
        // horizontal part takes the rest of the norm.
        let h = c3([0.4, 0.4, 0.7], 0.6);
        assert!((h.norm() - 0.7).abs() < 1e-12 && h.z == 0.6 && (h.x - h.y).abs() < 1e-15);
        // Scaling up to h_min would take h_z below the floor: the same.
        let h = c3([0.05, 0.0, -0.1], -0.1);
        assert!(
            (h.norm() - 0.2).abs() < 1e-12 && h.z == -0.1 && h.x > 0.0,
            "{h}"
        );
        // A floor beyond one step climbs by h_max.
        assert!(near(c3([0.1, 0.0, 0.0], 2.0), [0.0, 0.0, 0.7]));
        // Zero stays zero unless the floor lifts it.
        assert_eq!(c3([0.0; 3], NO_FLOOR), Vector3::zeros());
        assert_eq!(c3([0.0; 3], -0.3), Vector3::zeros());
        // The baselines' cap: no h_min, the same z bounds and floor.
        let cap = |h: [f64; 3], floor: f64| cap_displacement(&Vector3::from(h), &p, false, floor);
        assert!(near(cap([0.0, 0.0, -3.0], NO_FLOOR), [0.0, 0.0, -0.7]));
        assert!(near(cap([0.01, 0.0, -3.0], -0.2), [0.01, 0.0, -0.2]));
        assert!((cap([3.0, 3.0, 3.0], NO_FLOOR) - c3([3.0, 3.0, 3.0], NO_FLOOR)).norm() < 1e-12);
        // The planar bounds ignore the floor.
        assert_eq!(clamp_displacement(&v(0.3, 0.1), &p, true, 5.0), v(0.3, 0.1));
    }

    #[test]
    fn cap_has_no_floor() {
        let p = params();
        assert_eq!(
            cap_displacement(&v(0.03, 0.04), &p, true, NO_FLOOR),
            v(0.03, 0.04)
        );
        assert_eq!(
            cap_displacement(&v(1.0, -2.0), &p, true, NO_FLOOR),
            v(0.4, -0.4)
        );
    }

    /// Agent i on the ring at angle 0 (D_P from the target), its neighbours given as (angle in
    /// degrees around the target, radius, d_ij).
    fn ring_view(nbrs: &[(f64, f64, f64)]) -> LocalView {
        let me = v(D_P, 0.0);
        let at = |deg: f64, r: f64| {
            let t = deg.to_radians();
            v(r * t.cos(), r * t.sin())
        };
        let ns = nbrs
            .iter()
            .map(|&(deg, r, d)| neighbour(at(deg, r) - me, d, true))
            .collect();
        view(-me, ns)
    }

    /// The displacement that takes i along the ring to `deg`.
    fn along_ring(deg: f64) -> Vector3<f64> {
        let t = deg.to_radians();
        v(D_P * t.cos(), D_P * t.sin()) - v(D_P, 0.0)
    }

    fn guarded(view: &LocalView) -> CostModel {
        CostModel::new(view, &params(), true).with_order_guard()
    }

    /// Whether the guard penalises candidate h.
    fn blocked(m: &CostModel, h: Vector3<f64>) -> bool {
        let extra = m.eval(&h) - m.eval_unguarded(&h);
        assert!(extra == 0.0 || extra >= ORDER_PENALTY, "penalty {extra}");
        assert_eq!(m.eval(&h), m.eval_unguarded(&h) + m.guard_penalty(&h));
        extra > 0.0
    }

    /// The margin at the ring, in degrees (0.1 m of arc at d_p = 1.9 m).
    fn margin_deg() -> f64 {
        (ORDER_MIN_ARC / D_P).to_degrees()
    }

    #[test]
    fn order_guard_keeps_an_agent_between_its_ring_neighbours() {
        let s = 1.9; // ring neighbours' d_ij; the third neighbour is farther round the ring
        let w = ring_view(&[(20.0, 3.0, s), (-60.0, D_P, s), (180.0, D_P, 3.8)]);
        let m = guarded(&w);
        assert!(m.guarded());
        // Staying, moving radially and moving along the ring up to half of each gap less half
        // the margin are free; Λ_i itself is unchanged there.
        let ahead = 0.5 * (20.0 - margin_deg());
        let behind = 0.5 * (60.0 - margin_deg());
        for h in [
            Vector3::zeros(),
            v(0.3, 0.0),
            v(-0.3, 0.0),
            along_ring(ahead - 0.5),
            along_ring(-behind + 0.5),
        ] {
            assert!(!blocked(&m, h), "{h:?}");
            assert_eq!(
                m.eval(&h),
                local_cost(&w, &h, &params(), true),
                "the guard is only a penalty"
            );
        }
        // Past the half-gap on either side, and across a ring neighbour's ray, it costs.
        for deg in [ahead + 0.5, 25.0, -behind - 0.5, -70.0] {
            assert!(blocked(&m, along_ring(deg)), "{deg}°");
        }
        // The penalty grows with the distance past the edge, so the swarm has a way back.
        assert!(m.eval(&along_ring(30.0)) > m.eval(&along_ring(15.0)));
        // The four-lane evaluation agrees.
        let hs = [
            along_ring(5.0),
            along_ring(15.0),
            v(0.3, 0.0),
            along_ring(-40.0),
        ];
        let quad = m.eval_axes4(&hs.map(|h| [h.x, h.y]));
        for (h, c) in hs.iter().zip(quad) {
            assert!((c - m.eval(h)).abs() <= 1e-9 * c.abs().max(1.0), "{h:?}");
        }
    }

    #[test]
    fn order_guard_frees_an_agent_that_is_not_between_its_ring_neighbours() {
        // Both ring neighbours on the same side: i must be free to get between them.
        let w = ring_view(&[(20.0, D_P, 1.9), (80.0, D_P, 1.9)]);
        let m = guarded(&w);
        assert!(!m.guarded());
        assert!(!blocked(&m, along_ring(40.0)));
    }

    #[test]
    fn order_guard_falls_back_to_every_neighbour_in_view() {
        // One ring neighbour in view (the other out of range): every alive neighbour bounds i,
        // the nearest on each side; a failed member does not.
        let mut w = ring_view(&[(20.0, D_P, 1.9), (-90.0, D_P, 2.69), (-30.0, D_P, 3.8)]);
        w.neighbours[2].alive = false;
        let m = guarded(&w);
        assert!(m.guarded());
        let behind = 0.5 * (90.0 - margin_deg());
        assert!(!blocked(&m, along_ring(-behind + 0.5)));
        assert!(blocked(&m, along_ring(-behind - 0.5)));
        assert!(blocked(&m, along_ring(12.0)));
        // No neighbour, or i on the target: no guard.
        assert!(!guarded(&ring_view(&[])).guarded());
        let mut on_target = ring_view(&[(20.0, D_P, 1.9)]);
        on_target.to_target = Vector3::zeros();
        assert!(!guarded(&on_target).guarded());
    }

    #[test]
    fn order_guard_sends_an_agent_too_close_in_angle_back_out() {
        // 1° from a ring neighbour's ray, closer than the margin: staying costs, moving away
        // does not, and the dead-band test ignores the guard.
        let w = ring_view(&[(1.0, 3.5, 1.9), (-60.0, D_P, 1.9)]);
        let m = guarded(&w);
        assert!(blocked(&m, Vector3::zeros()));
        assert!(!blocked(&m, along_ring(-3.0)));
        assert_eq!(
            m.eval_unguarded(&Vector3::zeros()),
            local_cost(&w, &Vector3::zeros(), &params(), true)
        );
        // Squeezed between two neighbours closer than two margins: the middle of the gap.
        let w = ring_view(&[(1.0, 3.5, 1.9), (-1.0, 3.5, 1.9)]);
        let m = guarded(&w);
        assert!(!blocked(&m, v(0.3, 0.0)));
        assert!(blocked(&m, along_ring(1.0)));
        assert!(blocked(&m, along_ring(-1.0)));
        // ...and never the opposite ray.
        assert!(blocked(&m, v(-2.0 * D_P, 0.0)));
    }

    #[test]
    fn dead_band() {
        // On the ring with the neighbour at its desired distance: Λ(0) = 0 < Λ_min.
        let on = view(v(1.9, 0.0), vec![neighbour(v(0.0, 3.0), 3.0, true)]);
        assert!(in_dead_band(&on, &params(), true));
        // 0.2 m off the ring: ρ·0.04 = 0.2 ≥ 0.1.
        let off = view(v(2.1, 0.0), vec![neighbour(v(0.0, 3.0), 3.0, true)]);
        assert!(!in_dead_band(&off, &params(), true));
    }

    #[test]
    fn every_planner_builds_and_plans_through_the_common_interface() {
        use crate::planner::{build, PlannerKind};
        let cfg = super::testkit::config();
        let w = view(v(3.0, 1.0), vec![neighbour(v(0.5, 2.5), 3.0, true)]);
        for name in PlannerKind::NAMES {
            let planner = build(PlannerKind::by_name(name).unwrap(), &cfg).unwrap();
            let h = planner.plan(&w, &mut rng(0));
            assert!(
                h.x > 0.0 && h.x <= 0.4 && h.y.abs() <= 0.4 && h.z == 0.0,
                "{name}: {h}"
            );
        }
    }

    #[test]
    fn every_planner_plans_in_3d() {
        use crate::planner::{build, PlannerKind};
        let mut cfg = super::testkit::config();
        cfg.planar = false;
        // Target 3 m ahead and 1 m above: every planner climbs towards it, within the box in x
        // and y and the norm cap h_max (h_z's only bound, SPEC §4).
        let w = view(Vector3::new(3.0, 0.0, 1.0), vec![]);
        for name in PlannerKind::NAMES {
            let planner = build(PlannerKind::by_name(name).unwrap(), &cfg).unwrap();
            let h = planner.plan(&w, &mut rng(0));
            assert!(h.x > 0.0 && h.z > 0.0, "{name}: {h}");
            assert!(
                h.x <= 0.4 && h.y.abs() <= 0.4 && h.norm() <= 0.7 + 1e-12,
                "{name}: {h}"
            );
        }
        // PSO finds the point of the region nearest to the target: x on the box, the norm on
        // the cap, (0.4, 0, √(0.7² − 0.4²)) = (0.4, 0, 0.574) (the old ±0.4 m z box: (0.4, 0, 0.4)).
        let h = build(PlannerKind::Pso, &cfg).unwrap().plan(&w, &mut rng(0));
        assert!(
            (h - Vector3::new(0.4, 0.0, 0.33f64.sqrt())).norm() < 1e-3,
            "{h}"
        );
    }

    #[test]
    fn every_planner_keeps_the_reference_above_the_floor_clearance_in_3d() {
        use crate::planner::{build, Floor, PlannerKind};
        let mut cfg = super::testkit::config();
        cfg.planar = false;
        // The target flies at 1 m; the agent is at 2 m (P_d − x_i = (3, 0, −1)), the clearance
        // 1.8 m: h_z ≥ −0.2 although the target pulls the agent 1 m down.
        cfg.floor = Some(Floor {
            min_altitude: 1.8,
            target_altitude: 1.0,
        });
        let w = view(Vector3::new(3.0, 0.0, -1.0), vec![]);
        for name in PlannerKind::NAMES {
            let planner = build(PlannerKind::by_name(name).unwrap(), &cfg).unwrap();
            let h = planner.plan(&w, &mut rng(0));
            assert!(h.x > 0.0 && h.z >= -0.2 - 1e-12 && h.z < 0.0, "{name}: {h}");
            assert!(h.norm() <= 0.7 + 1e-12, "{name}: {h}");
        }
        // The PSO's optimum presses against the clearance: (0.4, 0, −0.2).
        let h = build(PlannerKind::Pso, &cfg).unwrap().plan(&w, &mut rng(0));
        assert!((h - Vector3::new(0.4, 0.0, -0.2)).norm() < 1e-4, "{h}");
        // Without the clearance it goes down towards the target; in 2-D the floor changes
        // nothing.
        cfg.floor = None;
        let h = build(PlannerKind::Pso, &cfg).unwrap().plan(&w, &mut rng(0));
        assert!(h.z < -0.5, "{h}");
        let mut flat = super::testkit::config();
        let w2 = view(v(3.0, 1.0), vec![neighbour(v(0.5, 2.5), 3.0, true)]);
        for name in PlannerKind::NAMES {
            let kind = PlannerKind::by_name(name).unwrap();
            flat.floor = None;
            let free = build(kind, &flat).unwrap().plan(&w2, &mut rng(3));
            flat.floor = Some(Floor {
                min_altitude: 5.0,
                target_altitude: 1.0,
            });
            assert_eq!(
                build(kind, &flat).unwrap().plan(&w2, &mut rng(3)),
                free,
                "{name}"
            );
        }
    }

    #[test]
    fn cost_validation_rejects_bad_values() {
        assert!(params().validate().is_ok());
        let mut p = params();
        p.sigma = 0.0;
        assert!(p.validate().unwrap_err().to_string().contains("cost.sigma"));
        let mut p = params();
        p.h_min = 0.8;
        assert!(p.validate().unwrap_err().to_string().contains("h_min"));
    }
}
