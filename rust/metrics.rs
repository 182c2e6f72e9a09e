//! Formation metrics (SPEC §7), per fleet per step: D_T, D_I, d_min and collisions over the
//! live agents. Distances are horizontal in 2-D planning.

use nalgebra::Vector3;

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
}

impl Metrics {
    /// Before the first observation: every metric undefined.
    pub const UNDEFINED: Self = Self {
        d_t: f64::NAN,
        d_i: f64::NAN,
        d_min: f64::NAN,
        collisions: 0,
    };

    pub fn as_array(&self) -> [f64; 4] {
        [self.d_t, self.d_i, self.d_min, f64::from(self.collisions)]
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

/// Compute the metrics and mark each agent that is part of a colliding pair. `alive` selects
/// the agents of D_T, D_I and d_min (the active ones); `body` the physical bodies in the air
/// that can collide (active and failing: a failing member is still a drone until it lands).
pub fn compute(
    pos: &[Vector3<f64>],
    alive: &[bool],
    body: &[bool],
    radius: &[f64],
    target: &Vector3<f64>,
    planar: bool,
    collided: &mut [bool],
) -> Metrics {
    let n = pos.len();
    let (mut sum_t, mut live) = (0.0, 0usize);
    let (mut sum_i, mut pairs) = (0.0, 0usize);
    let mut d_min = f64::INFINITY;
    let mut collisions = 0;
    collided.iter_mut().for_each(|c| *c = false);
    for i in 0..n {
        if alive[i] {
            live += 1;
            sum_t += dist(&(pos[i] - target), planar);
        }
        if !body[i] {
            continue;
        }
        for j in (i + 1)..n {
            if !body[j] {
                continue;
            }
            // Collisions are physical contact: always the 3-D distance.
            let d3 = (pos[i] - pos[j]).norm();
            if d3 < radius[i] + radius[j] {
                collisions += 1;
                collided[i] = true;
                collided[j] = true;
            }
            if alive[i] && alive[j] {
                let d = dist(&(pos[i] - pos[j]), planar);
                sum_i += d;
                pairs += 1;
                d_min = d_min.min(d);
            }
        }
    }
    Metrics {
        d_t: if live > 0 {
            sum_t / live as f64
        } else {
            f64::NAN
        },
        d_i: if pairs > 0 {
            sum_i / pairs as f64
        } else {
            f64::NAN
        },
        d_min: if pairs > 0 { d_min } else { f64::NAN },
        collisions,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn triangle_metrics() {
        let r = 1.9;
        let pos: Vec<_> = (0..3)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 3.0;
                Vector3::new(r * a.cos(), r * a.sin(), 1.0)
            })
            .collect();
        let mut col = [false; 3];
        let m = compute(
            &pos,
            &[true; 3],
            &[true; 3],
            &[0.2; 3],
            &Vector3::new(0.0, 0.0, 1.0),
            true,
            &mut col,
        );
        assert!((m.d_t - 1.9).abs() < 1e-12);
        assert!((m.d_i - 1.9 * 3f64.sqrt()).abs() < 1e-12);
        assert!((m.d_min - m.d_i).abs() < 1e-12);
        assert_eq!(m.collisions, 0);
        // A dead agent leaves the means.
        let m2 = compute(
            &pos,
            &[true, true, false],
            &[true, true, false],
            &[0.2; 3],
            &Vector3::new(0.0, 0.0, 1.0),
            true,
            &mut col,
        );
        assert!((m2.d_i - 1.9 * 3f64.sqrt()).abs() < 1e-12);
        let one = compute(
            &pos,
            &[true, false, false],
            &[true, false, false],
            &[0.2; 3],
            &Vector3::zeros(),
            true,
            &mut col,
        );
        assert!(one.d_i.is_nan() && one.d_min.is_nan());
    }

    #[test]
    fn collisions_are_counted_and_marked() {
        let pos = vec![
            Vector3::zeros(),
            Vector3::new(0.3, 0.0, 0.0),
            Vector3::new(5.0, 0.0, 0.0),
        ];
        let mut col = [false; 3];
        let m = compute(
            &pos,
            &[true; 3],
            &[true; 3],
            &[0.2; 3],
            &Vector3::zeros(),
            true,
            &mut col,
        );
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
        let m = compute(
            &pos,
            &[true, false, true],
            &[true, true, true],
            &[0.2; 3],
            &Vector3::zeros(),
            true,
            &mut col,
        );
        assert_eq!(m.collisions, 1);
        assert_eq!(col, [true, true, false]);
        assert!(
            (m.d_min - 5.0).abs() < 1e-12,
            "d_min over the live pair only"
        );
        // Landed (not a body): no collision.
        let m = compute(
            &pos,
            &[true, false, true],
            &[true, false, true],
            &[0.2; 3],
            &Vector3::zeros(),
            true,
            &mut col,
        );
        assert_eq!(m.collisions, 0);
    }
}
