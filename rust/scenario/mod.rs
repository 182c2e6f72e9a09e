//! Scenarios (SPEC §6): each is a documented default [`Config`]; every part (target motion,
//! disturbances, failure schedule, n, geometry, airframe, randomisation) is a config field, so
//! users compose their own. The parts that run during an episode live in `target` and
//! `disturbance`; they know nothing of the simulator.

pub mod disturbance;
pub mod target;

use crate::error::{Error, Result};
use crate::params::{Config, Disturbance, Failure, TargetMotion};

/// Registered scenario names.
pub const NAMES: [&str; 5] = [
    "fixed_target",
    "switching_target",
    "disturbance",
    "moving_target",
    "member_failure",
];

/// The default configuration of scenario `name` for `n_agents` drones.
pub fn config(name: &str, n_agents: usize) -> Result<Config> {
    let mut c = Config {
        n_agents,
        ..Config::default()
    };
    match name {
        // §3.2 / Figs 2–5: random starts, static target at the origin; the 20-run comparison.
        "fixed_target" => {}
        // §4.2 / Figs 7–9: four waypoints on the corners of a 3 m square, switching every 20 s;
        // the episode covers one full round.
        "switching_target" => {
            c.target = TargetMotion::Switching {
                waypoints: vec![[1.5, 1.5], [-1.5, 1.5], [-1.5, -1.5], [1.5, -1.5]],
                interval: 20.0,
            };
            c.sim.episode_time = 80.0;
        }
        // §4.3 / Figs 10–11: fixed target under unknown disturbances.
        "disturbance" => {
            c.disturbance = default_disturbance();
        }
        // §4.4 / Figs 12–14: the target circles the origin under (milder) disturbances.
        "moving_target" => {
            c.target = TargetMotion::Circle {
                center: [0.0, 0.0],
                radius: 2.0,
                angular_speed: 0.05,
            };
            c.disturbance = Disturbance {
                impulse_rate: 0.05,
                gust_rate: 0.02,
                ..default_disturbance()
            };
            c.sim.episode_time = 60.0;
        }
        // §4.5 / Figs 15–16: member 0 fails at t = 3 s, during the approach, lands and leaves.
        "member_failure" => {
            c.failures = vec![Failure {
                agent: 0,
                time: 3.0,
            }];
        }
        _ => {
            return Err(Error::UnknownScenario {
                name: name.to_string(),
                valid: NAMES.iter().map(|s| (*s).to_string()).collect(),
            })
        }
    }
    Ok(c)
}

/// The `disturbance` scenario's model: kicks of 0.5 m/s about every 10 s per drone, gusts of
/// 1 m/s² for 1.5 s about every 20 s, and a random steady wind of 0.5 m/s per axis.
fn default_disturbance() -> Disturbance {
    Disturbance {
        wind: [0.0; 3],
        wind_std: 0.5,
        impulse_rate: 0.1,
        impulse_std: 0.5,
        gust_rate: 0.05,
        gust_accel: 1.0,
        gust_duration: 1.5,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_scenario_validates() {
        for name in NAMES {
            for n in [1, 3, 7] {
                config(name, n).unwrap().validate().unwrap();
            }
        }
    }

    #[test]
    fn unknown_scenario_lists_valid_names() {
        let e = config("nope", 3).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("fixed_target") && e.contains("member_failure"));
    }
}
