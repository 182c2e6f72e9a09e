//! Target motion (SPEC §6): where P_d is and how fast it moves.

use nalgebra::Vector3;
use rand_distr::{Distribution, StandardNormal};

use crate::params::TargetMotion;
use crate::rng::Rng;

/// The target's running state. Positions are horizontal; z is the flight altitude, so that in
/// 2-D planning the cost's and the metrics' distances are horizontal (SPEC §4).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TargetState {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    /// Index of the current leg (switching targets); 0 otherwise.
    pub leg: usize,
}

impl TargetState {
    pub fn reset(motion: &TargetMotion, altitude: f64, rng: &mut Rng) -> Self {
        let mut s = Self {
            position: Vector3::new(0.0, 0.0, altitude),
            velocity: Vector3::zeros(),
            leg: 0,
        };
        s.set_time(motion, 0.0, 0.0, rng);
        s
    }

    /// Move the target to time `t` (`dt` since the last call). Only the random walk is
    /// stateful; the rest are closed-form in t.
    pub fn set_time(&mut self, motion: &TargetMotion, t: f64, dt: f64, rng: &mut Rng) {
        let z = self.position.z;
        match motion {
            TargetMotion::Fixed { position } => {
                self.position = Vector3::new(position[0], position[1], z);
            }
            TargetMotion::Switching {
                waypoints,
                interval,
            } => {
                // Floor with a small guard so a switch lands exactly on the step it is due.
                self.leg = ((t / interval) + 1e-9).floor() as usize;
                let w = waypoints[self.leg % waypoints.len()];
                self.position = Vector3::new(w[0], w[1], z);
            }
            TargetMotion::Circle {
                center,
                radius,
                angular_speed,
            } => {
                let (s, c) = (angular_speed * t).sin_cos();
                self.position = Vector3::new(center[0] + radius * c, center[1] + radius * s, z);
                self.velocity = Vector3::new(-s, c, 0.0) * (radius * angular_speed);
            }
            TargetMotion::Line { start, end, speed } => {
                let d = ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2)).sqrt();
                if d == 0.0 || *speed == 0.0 {
                    self.position = Vector3::new(start[0], start[1], z);
                    self.velocity = Vector3::zeros();
                } else {
                    // Triangle wave along the segment.
                    let period = 2.0 * d / speed;
                    let ph = (t % period) / period;
                    let (frac, dir) = if ph < 0.5 {
                        (2.0 * ph, 1.0)
                    } else {
                        (2.0 - 2.0 * ph, -1.0)
                    };
                    let u = [(end[0] - start[0]) / d, (end[1] - start[1]) / d];
                    self.position =
                        Vector3::new(start[0] + u[0] * d * frac, start[1] + u[1] * d * frac, z);
                    self.velocity = Vector3::new(u[0], u[1], 0.0) * (dir * speed);
                }
            }
            TargetMotion::RandomWalk { speed, tau, radius } => {
                if dt > 0.0 {
                    // Exact discretisation of an Ornstein–Uhlenbeck velocity.
                    let a = (-dt / tau).exp();
                    let s = speed * (1.0 - a * a).sqrt();
                    for k in 0..2 {
                        let n: f64 = StandardNormal.sample(rng);
                        self.velocity[k] = a * self.velocity[k] + s * n;
                    }
                    // Steer back inside the allowed disc.
                    let r = self.position.xy().norm();
                    if r > *radius {
                        let out = self.position.xy() / r;
                        let radial = self.velocity.xy().dot(&out);
                        if radial > 0.0 {
                            self.velocity.x -= 2.0 * radial * out.x;
                            self.velocity.y -= 2.0 * radial * out.y;
                        }
                    }
                    self.position += self.velocity * dt;
                    self.position.z = z;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{stream, Stream};

    #[test]
    fn switching_target_visits_waypoints_in_order() {
        let m = TargetMotion::Switching {
            waypoints: vec![[1.0, 0.0], [0.0, 1.0]],
            interval: 2.0,
        };
        let mut rng = stream(0, 0, 0, Stream::Scenario);
        let mut s = TargetState::reset(&m, 1.0, &mut rng);
        assert_eq!(s.position, Vector3::new(1.0, 0.0, 1.0));
        s.set_time(&m, 2.0, 0.1, &mut rng);
        assert_eq!((s.leg, s.position), (1, Vector3::new(0.0, 1.0, 1.0)));
        s.set_time(&m, 4.05, 0.1, &mut rng);
        assert_eq!(s.position, Vector3::new(1.0, 0.0, 1.0));
    }

    #[test]
    fn circle_velocity_is_the_derivative_of_position() {
        let m = TargetMotion::Circle {
            center: [1.0, 2.0],
            radius: 2.0,
            angular_speed: 0.3,
        };
        let mut rng = stream(0, 0, 0, Stream::Scenario);
        let mut s = TargetState::reset(&m, 1.0, &mut rng);
        s.set_time(&m, 1.0, 0.1, &mut rng);
        let (p1, v) = (s.position, s.velocity);
        s.set_time(&m, 1.0 + 1e-6, 1e-6, &mut rng);
        assert!(((s.position - p1) / 1e-6 - v).norm() < 1e-5);
    }

    #[test]
    fn random_walk_stays_near_its_disc() {
        let m = TargetMotion::RandomWalk {
            speed: 0.5,
            tau: 2.0,
            radius: 3.0,
        };
        let mut rng = stream(1, 0, 0, Stream::Scenario);
        let mut s = TargetState::reset(&m, 1.0, &mut rng);
        let mut far: f64 = 0.0;
        for k in 1..20_000 {
            s.set_time(&m, k as f64 * 0.1, 0.1, &mut rng);
            far = far.max(s.position.xy().norm());
        }
        assert!(far < 4.5, "walk went {far} m out");
        assert!(far > 1.0, "walk barely moved");
    }
}
