//! Scenarios (SPEC §6): each is a documented default [`Config`]; every part (target motion,
//! disturbances, failure schedule, n, geometry, airframe, randomisation) is a config field, so
//! users compose their own. The parts that run during an episode live in `target` and
//! `disturbance`; they know nothing of the simulator.

pub mod disturbance;
pub mod target;

use crate::error::{Error, Result};
use crate::params::{self, Config, Disturbance, Failure, TargetMotion};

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
    with_swarm_geometry(&mut c);
    Ok(c)
}

/// The default geometry for the config's n (SPEC §10): the ring radius grows so that ring
/// neighbours keep the n ≤ 6 spacing, the start square so that n drones fit 1 m apart, and the
/// arena so that it holds the ring around the target's whole path and the starts, with 10 m
/// of margin. For n ≤ 6 these are the paper's values (d_p = 1.9 m, ±5 m starts, ±20 m arena).
/// With it go the PSO's rules for n > 3: settling (`pso.settle`, [`params::swarm_settle`]) and
/// the order guard (`pso.keep_order`).
pub fn with_swarm_geometry(c: &mut Config) {
    let n = c.n_agents;
    c.pso.settle = params::swarm_settle(n);
    c.pso.keep_order = n > 3;
    let d_p = Config::default().geometry.target_distance;
    c.geometry.target_distance = params::swarm_radius(d_p, n);
    c.start.half_width = params::start_half_width(n, c.start.min_separation);
    let reach = c.target.extent() + c.geometry.target_distance;
    c.termination.arena_half_width = c
        .termination
        .arena_half_width
        .max(reach.max(c.start.half_width) + 10.0);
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
    fn swarm_geometry_grows_with_n() {
        for name in NAMES {
            for n in [1, 2, 6, 7, 12, 48, 96, 192, 1024] {
                let c = config(name, n).unwrap();
                c.validate()
                    .unwrap_or_else(|e| panic!("{name}, n = {n}: {e}"));
                let d = c.desired_pairs();
                if n >= 2 {
                    // Ring neighbours at least the n = 6 spacing (d_p), never closer.
                    assert!(d[1] >= 1.9 - 1e-9, "{name} n = {n}: spacing {}", d[1]);
                }
                // The paper's dead-band for its three agents, settling beyond (SPEC §10).
                let settle = if n <= 3 { 0.0 } else { params::SWARM_SETTLE };
                assert_eq!(c.pso.settle, settle, "{name} n = {n}");
                assert_eq!(c.pso.keep_order, n > 3, "{name} n = {n}");
                if n <= 6 {
                    assert_eq!(c.geometry.target_distance, 1.9);
                    assert_eq!(c.start.half_width, 5.0);
                    assert_eq!(c.termination.arena_half_width, 20.0);
                } else {
                    assert!((d[1] - 1.9).abs() < 1e-9, "n = {n}: spacing {}", d[1]);
                }
            }
        }
        let c = config("fixed_target", 12).unwrap();
        assert!((c.geometry.target_distance - 3.6707).abs() < 1e-3);
        let c = config("fixed_target", 48).unwrap();
        assert!((c.geometry.target_distance - 14.5).abs() < 0.05);
        assert_eq!(c.slots(), 6);
        assert_eq!(config("fixed_target", 4).unwrap().slots(), 3);
    }

    #[test]
    fn impossible_geometry_is_refused() {
        let mut c = config("fixed_target", 48).unwrap();
        c.geometry.target_distance = 1.9; // ring neighbours 0.25 m apart
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("within two body radii"), "{e}");
        let mut c = config("fixed_target", 3).unwrap();
        c.geometry.target_distance = 25.0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("leaves the arena"), "{e}");
    }

    #[test]
    fn unknown_scenario_lists_valid_names() {
        let e = config("nope", 3).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("fixed_target") && e.contains("member_failure"));
    }
}
