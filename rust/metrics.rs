//! Formation metrics (SPEC §7, §10), per fleet per step: D_T, D_I, d_min, collisions and the
//! formation error E_F over the live agents. Distances are horizontal in 2-D planning.
//!
//! Cost: D_T and E_F are O(n). D_I is a mean over all pairs, O(n²), and says little of a swarm:
//! it is computed up to [`ALL_PAIRS_MAX`] agents and NaN above. For larger fleets d_min and the
//! collisions come from the neighbour grid (every pair within range l; collisions are closer
//! than l by construction), with an all-pairs pass only if no pair at all is within l.

use nalgebra::Vector3;

use crate::neighbours::Grid;

/// One step's metrics of one fleet. Undefined values (no live agent, or fewer than two) are NaN.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    /// Mean distance of live agents to the target, m.
    pub d_t: f64,
    /// Mean pairwise distance of live agents, m.
    pub d_i: f64,
    /// Minimum pairwise distance of live agents, m.
    pub d_min: f64,
    /// Pairs of drones in the air (active or failing) closer than the sum of their body radii.
    pub collisions: u32,
    /// Formation error E_F (SPEC §10): mean |‖x_i − x_j‖ − d_ij| over the live ring-neighbour
    /// pairs (i, i + 1 mod n), m.
    pub e_f: f64,
}

impl Metrics {
    /// Before the first observation: every metric undefined.
    pub const UNDEFINED: Self = Self {
        d_t: f64::NAN,
        d_i: f64::NAN,
        d_min: f64::NAN,
        collisions: 0,
        e_f: f64::NAN,
    };

    /// In the output's order: D_T, D_I, d_min, collisions, E_F.
    pub fn as_array(&self) -> [f64; crate::outputs::N_METRICS] {
        [
            self.d_t,
            self.d_i,
            self.d_min,
            f64::from(self.collisions),
            self.e_f,
        ]
    }
}

#[inline]
pub fn dist(v: &Vector3<f64>, planar: bool) -> f64 {
    if planar {
        // Plain sqrt: libm's hypot guards against overflow we cannot reach, at 10× the cost.
        (v.x * v.x + v.y * v.y).sqrt()
    } else {
        v.norm()
    }
}

/// Fleets up to this size get the exact all-pairs D_I; above it D_I is NaN.
pub const ALL_PAIRS_MAX: usize = 64;

/// Everything [`compute`] reads besides positions.
pub struct Fleet<'a> {
    /// The agents of D_T, D_I, d_min and E_F (the active ones).
    pub alive: &'a [bool],
    /// The physical bodies in the air that can collide (active and failing: a failing member
    /// is still a drone until it lands).
    pub body: &'a [bool],
    pub radius: &'a [f64],
    /// d_{i,i+1} of each ring-neighbour pair (i, i + 1 mod n); empty below 2 agents.
    pub ring: &'a [f64],
    pub target: &'a Vector3<f64>,
    pub planar: bool,
    /// Communication range l, the grid's cell.
    pub range: f64,
}

/// Compute the metrics and mark each agent that is part of a colliding pair.
pub fn compute(
    pos: &[Vector3<f64>],
    f: &Fleet<'_>,
    grid: &mut Grid,
    collided: &mut [bool],
) -> Metrics {
    let n = pos.len();
    let (alive, body, radius, planar) = (f.alive, f.body, f.radius, f.planar);
    let (mut sum_t, mut live) = (0.0, 0usize);
    let (mut sum_i, mut pairs) = (0.0, 0usize);
    let mut d_min = f64::INFINITY;
    let mut collisions = 0;
    collided.iter_mut().for_each(|c| *c = false);
    // One pair of bodies: contact (always the 3-D distance), and for two live agents the
    // distance of D_I and d_min.
    // `d` is their distance in the metrics' norm (horizontal in 2-D planning), never more than
    // the 3-D one: only a pair that close needs the 3-D test.
    let mut pair = |i: usize, j: usize, d: f64, d_min: &mut f64, collisions: &mut u32| {
        let touch = radius[i] + radius[j];
        if d < touch && (pos[i] - pos[j]).norm() < touch {
            *collisions += 1;
            collided[i] = true;
            collided[j] = true;
        }
        if alive[i] && alive[j] {
            *d_min = d_min.min(d);
            Some(d)
        } else {
            None
        }
    };
    for i in 0..n {
        if alive[i] {
            live += 1;
            sum_t += dist(&(pos[i] - f.target), planar);
        }
    }
    if n <= ALL_PAIRS_MAX {
        for i in (0..n).filter(|&i| body[i]) {
            for j in ((i + 1)..n).filter(|&j| body[j]) {
                let d = dist(&(pos[i] - pos[j]), planar);
                if let Some(d) = pair(i, j, d, &mut d_min, &mut collisions) {
                    sum_i += d;
                    pairs += 1;
                }
            }
        }
    } else {
        // Every pair within l once (a no-op rebuild when observe indexed these positions).
        grid.build(pos, f.range);
        for &(i, j) in grid.pairs(f.range) {
            let (i, j) = (i as usize, j as usize);
            if body[i] && body[j] {
                let d = dist(&(pos[i] - pos[j]), planar);
                if d <= f.range {
                    pair(i, j, d, &mut d_min, &mut collisions);
                }
            }
        }
        if d_min.is_infinite() && live >= 2 {
            // No live pair within l: the nearest pair is farther; find it the long way (rare).
            for i in (0..n).filter(|&i| alive[i]) {
                for j in ((i + 1)..n).filter(|&j| alive[j]) {
                    d_min = d_min.min(dist(&(pos[i] - pos[j]), planar));
                }
            }
        }
    }
    let (mut sum_f, mut ring_pairs) = (0.0, 0usize);
    for (i, d_ij) in f.ring.iter().enumerate() {
        let j = (i + 1) % n;
        if alive[i] && alive[j] {
            sum_f += (dist(&(pos[i] - pos[j]), planar) - d_ij).abs();
            ring_pairs += 1;
        }
    }
    let mean = |s: f64, k: usize| if k > 0 { s / k as f64 } else { f64::NAN };
    Metrics {
        d_t: mean(sum_t, live),
        d_i: if n <= ALL_PAIRS_MAX {
            mean(sum_i, pairs)
        } else {
            f64::NAN
        },
        d_min: if live >= 2 { d_min } else { f64::NAN },
        collisions,
        e_f: mean(sum_f, ring_pairs),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn run(pos: &[Vector3<f64>], alive: &[bool], ring: &[f64], col: &mut [bool]) -> Metrics {
        run_bodies(pos, alive, alive, ring, col)
    }

    fn run_bodies(
        pos: &[Vector3<f64>],
        alive: &[bool],
        body: &[bool],
        ring: &[f64],
        col: &mut [bool],
    ) -> Metrics {
        let radius = vec![0.2; pos.len()];
        let target = Vector3::new(0.0, 0.0, 1.0);
        let f = Fleet {
            alive,
            body,
            radius: &radius,
            ring,
            target: &target,
            planar: true,
            range: 5.0,
        };
        compute(pos, &f, &mut Grid::default(), col)
    }

    #[test]
    fn triangle_metrics() {
        let r = 1.9;
        let pos: Vec<_> = (0..3)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 3.0;
                Vector3::new(r * a.cos(), r * a.sin(), 1.0)
            })
            .collect();
        let chord = 1.9 * 3f64.sqrt();
        let mut col = [false; 3];
        let m = run(&pos, &[true; 3], &[chord; 3], &mut col);
        assert!((m.d_t - 1.9).abs() < 1e-12);
        assert!((m.d_i - chord).abs() < 1e-12);
        assert!((m.d_min - m.d_i).abs() < 1e-12);
        assert!(m.e_f.abs() < 1e-12);
        assert_eq!(m.collisions, 0);
        // A dead agent leaves the means; E_F keeps the one live ring pair (0, 1).
        let m2 = run(&pos, &[true, true, false], &[chord + 0.5; 3], &mut col);
        assert!((m2.d_i - chord).abs() < 1e-12);
        assert!((m2.e_f - 0.5).abs() < 1e-12);
        let one = run(&pos, &[true, false, false], &[chord; 3], &mut col);
        assert!(one.d_i.is_nan() && one.d_min.is_nan() && one.e_f.is_nan());
    }

    #[test]
    fn collisions_are_counted_and_marked() {
        let pos = vec![
            Vector3::zeros(),
            Vector3::new(0.3, 0.0, 0.0),
            Vector3::new(5.0, 0.0, 0.0),
        ];
        let mut col = [false; 3];
        let m = run(&pos, &[true; 3], &[1.0; 3], &mut col);
        assert_eq!(m.collisions, 1);
        assert_eq!(col, [true, true, false]);
    }

    #[test]
    fn a_failing_member_is_a_body_but_not_in_the_means() {
        // Agent 1 is failing (not alive, still in the air) 0.24 m from agent 0.
        let pos = vec![
            Vector3::zeros(),
            Vector3::new(0.24, 0.0, 0.0),
            Vector3::new(5.0, 0.0, 0.0),
        ];
        let mut col = [false; 3];
        let m = run_bodies(&pos, &[true, false, true], &[true; 3], &[1.0; 3], &mut col);
        assert_eq!(m.collisions, 1);
        assert_eq!(col, [true, true, false]);
        assert!(
            (m.d_min - 5.0).abs() < 1e-12,
            "d_min over the live pair only"
        );
        // Landed (not a body): no collision.
        let m = run_bodies(
            &pos,
            &[true, false, true],
            &[true, false, true],
            &[1.0; 3],
            &mut col,
        );
        assert_eq!(m.collisions, 0);
    }

    #[test]
    fn a_large_fleet_gets_the_same_d_min_and_collisions_from_the_grid() {
        let mut rng = crate::rng::Rng::seed_from_u64(3);
        let n = 400;
        let pos: Vec<_> = (0..n)
            .map(|_| Vector3::new(rng.random::<f64>() * 80.0, rng.random::<f64>() * 80.0, 1.0))
            .collect();
        let alive: Vec<bool> = (0..n).map(|i| i % 7 != 0).collect();
        let mut col = vec![false; n];
        let m = run(&pos, &alive, &vec![2.0; n], &mut col);
        let (mut d_min, mut hits, mut want_col) = (f64::INFINITY, 0, vec![false; n]);
        for i in 0..n {
            for j in (i + 1)..n {
                if alive[i] && alive[j] {
                    let d = (pos[i] - pos[j]).norm();
                    d_min = d_min.min(d);
                    if d < 0.4 {
                        hits += 1;
                        want_col[i] = true;
                        want_col[j] = true;
                    }
                }
            }
        }
        assert_eq!(m.d_min, d_min);
        assert_eq!(m.collisions, hits);
        assert!(hits > 0, "the test needs some collisions");
        assert_eq!(col, want_col);
        assert!(m.d_i.is_nan(), "D_I is not computed above ALL_PAIRS_MAX");
        // Spread out so that no pair is within range: the all-pairs fallback.
        let far: Vec<_> = (0..n)
            .map(|i| Vector3::new(i as f64 * 6.0, 0.0, 1.0))
            .collect();
        let m = run(&far, &vec![true; n], &vec![6.0; n], &mut col);
        assert_eq!(m.d_min, 6.0);
        // Ring pairs (i, i + 1) hold 6 m as desired; only the closing pair (n − 1, 0) is off.
        let want = (6.0 * (n - 1) as f64 - 6.0) / n as f64;
        assert!((m.e_f - want).abs() < 1e-9, "E_F {} != {want}", m.e_f);
    }
}
