//! Unknown external disturbances (SPEC §6): Poisson impulses (velocity kicks) and gusts (a
//! force held for a duration), drawn per drone from its own stream, plus the steady wind.

use nalgebra::Vector3;
use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};

use crate::params::Disturbance;
use crate::rng::Rng;

/// One drone's active gust.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Gust {
    /// Acceleration of the gust, m/s² (force = m·accel).
    pub accel: Vector3<f64>,
    /// Time left, s.
    pub remaining: f64,
}

/// Draw the events of one step of length `dt` for one drone: returns the velocity kick (m/s)
/// and updates the gust. Consumes the same number of draws whatever happens, so a stream's
/// position depends only on the step count.
pub fn step_events(d: &Disturbance, gust: &mut Gust, dt: f64, rng: &mut Rng) -> Vector3<f64> {
    let u_imp: f64 = rng.random();
    let u_gust: f64 = rng.random();
    let nx: f64 = StandardNormal.sample(rng);
    let ny: f64 = StandardNormal.sample(rng);
    let ang: f64 = rng.random::<f64>() * std::f64::consts::TAU;
    let mut kick = Vector3::zeros();
    if u_imp < 1.0 - (-d.impulse_rate * dt).exp() {
        kick = Vector3::new(nx, ny, 0.0) * d.impulse_std;
    }
    gust.remaining -= dt;
    // Within a billionth of a step of zero is zero: the countdown accumulates rounding, and
    // 1.0 − 10 × 0.1 = 1.4e-16 held a 1 s gust for an eleventh step (1.5 s happened to end on
    // −1.9e-16, so the default's 15 steps stand).
    if gust.remaining <= 1e-9 * dt {
        gust.accel = Vector3::zeros();
        gust.remaining = 0.0;
    }
    if u_gust < 1.0 - (-d.gust_rate * dt).exp() {
        let (s, c) = ang.sin_cos();
        gust.accel = Vector3::new(c, s, 0.0) * d.gust_accel;
        gust.remaining = d.gust_duration;
    }
    kick
}

/// The fleet's steady wind for an episode: the configured mean plus N(0, wind_std²) per axis
/// horizontally.
pub fn episode_wind(d: &Disturbance, rng: &mut Rng) -> Vector3<f64> {
    let nx: f64 = StandardNormal.sample(rng);
    let ny: f64 = StandardNormal.sample(rng);
    Vector3::new(
        d.wind[0] + d.wind_std * nx,
        d.wind[1] + d.wind_std * ny,
        d.wind[2],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{stream, Stream};

    #[test]
    fn impulse_rate_matches_poisson_mean() {
        let d = Disturbance {
            impulse_rate: 0.5,
            impulse_std: 1.0,
            ..Disturbance::default()
        };
        let mut rng = stream(3, 0, 0, Stream::Disturbance);
        let mut g = Gust::default();
        let steps = 200_000;
        let kicks = (0..steps)
            .filter(|_| step_events(&d, &mut g, 0.1, &mut rng).norm() > 0.0)
            .count();
        let expected = 0.5 * 0.1 * steps as f64;
        assert!(
            (kicks as f64 - expected).abs() < 0.05 * expected,
            "{kicks} vs {expected}"
        );
    }

    /// Steps in which one gust of `duration` acts, at planning period `dt`.
    fn gust_steps(duration: f64, dt: f64) -> usize {
        let mut d = Disturbance {
            gust_rate: 1e3,
            gust_accel: 2.0,
            gust_duration: duration,
            ..Disturbance::default()
        };
        let mut rng = stream(3, 0, 0, Stream::Disturbance);
        let mut g = Gust::default();
        step_events(&d, &mut g, dt, &mut rng);
        assert!(g.accel.norm() > 0.0, "the first step draws a gust");
        d.gust_rate = 0.0;
        let mut steps = 1;
        while {
            step_events(&d, &mut g, dt, &mut rng);
            g.accel.norm() > 0.0
        } {
            steps += 1;
            assert!(steps < 100_000, "the gust never ends");
        }
        steps
    }

    #[test]
    fn a_gust_acts_for_its_duration_in_whole_steps() {
        // A duration that is a whole number of steps acts for exactly that many, whatever the
        // rounding of the countdown (1.0 s at 0.1 s acted for 11 steps, 0.7 s for 8).
        for (duration, dt, steps) in [
            (1.5, 0.1, 15),
            (1.0, 0.1, 10),
            (0.7, 0.1, 7),
            (0.3, 0.1, 3),
            (2.0, 0.05, 40),
            (0.6, 0.2, 3),
        ] {
            assert_eq!(gust_steps(duration, dt), steps, "{duration} s at {dt} s");
        }
        // Otherwise it acts over the steps that cover it.
        assert_eq!(gust_steps(0.25, 0.1), 3);
    }

    #[test]
    fn gusts_last_their_duration() {
        let d = Disturbance {
            gust_rate: 1000.0,
            gust_accel: 2.0,
            gust_duration: 0.3,
            ..Disturbance::default()
        };
        let mut rng = stream(3, 0, 0, Stream::Disturbance);
        let mut g = Gust::default();
        step_events(&d, &mut g, 0.1, &mut rng);
        assert!((g.accel.norm() - 2.0).abs() < 1e-12);
        assert!((g.remaining - 0.3).abs() < 1e-12);
    }
}
