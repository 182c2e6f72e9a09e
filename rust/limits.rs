//! The documented range of every numeric configuration field, in one table that the sections'
//! `validate()` check against, that Python exports (`_core.LIMITS`) to fuzz the configuration,
//! and that docs/LIMITS.md reproduces.
//!
//! Why bounds at all: a size, count or time sets how much memory a call allocates and how long
//! it runs with the GIL released (where Ctrl-C cannot reach it), and a length or gain far off
//! the arena's scale turns the f32 outputs into inf. Each range below is wide enough for any
//! physical use of a quadrotor fleet and narrow enough that, together with the others, every
//! output stays finite and every call ends.

use crate::error::{Error, Result};

/// One field's range: `lo ≤ v ≤ hi`, with `lo` itself excluded when `open_lo`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limit {
    /// Field path; `[]` stands for any index (`disturbance.wind[]`).
    pub path: &'static str,
    pub lo: f64,
    pub hi: f64,
    pub open_lo: bool,
    /// A whole number (a count or an index).
    pub integer: bool,
    /// The reason for the range, for the error message and the docs.
    pub why: &'static str,
}

const fn real(path: &'static str, lo: f64, hi: f64, why: &'static str) -> Limit {
    Limit {
        path,
        lo,
        hi,
        open_lo: false,
        integer: false,
        why,
    }
}

/// `lo < v ≤ hi`.
const fn pos(path: &'static str, lo: f64, hi: f64, why: &'static str) -> Limit {
    Limit {
        path,
        lo,
        hi,
        open_lo: true,
        integer: false,
        why,
    }
}

const fn count(path: &'static str, lo: f64, hi: f64, why: &'static str) -> Limit {
    Limit {
        path,
        lo,
        hi,
        open_lo: false,
        integer: true,
        why,
    }
}

/// Positions and lengths: the arena is at most 10 km across its half width, so distances
/// squared stay far inside f32 and f64 (SPEC §6 flies in a 20 m arena).
const ARENA: f64 = 1e4;
const WHY_LEN: &str = "within the arena's scale (10 km), so costs and observations stay finite";

/// Upper bound of physics substeps per env step (`sim.plan_dt / sim.sim_dt`): the default is
/// 20; 5000 keeps one step of one fleet in the milliseconds.
pub const MAX_SUBSTEPS: usize = 5000;
/// Upper bound of env steps per episode (`sim.episode_time / sim.plan_dt`).
pub const MAX_EPISODE_STEPS: usize = 10_000_000;
/// Upper bound of cost evaluations of one PSO plan (`pso.particles · pso.iterations`; the
/// paper's 80 · 30 = 2400): one agent's plan stays under ~0.1 s.
pub const MAX_PSO_EVALUATIONS: usize = 1_000_000;
/// Upper bound of `cost.c / cost.sigma`: the repulsion weight 1 + exp((c − d)/σ) of eq. 13 is
/// at most 1 + e⁴⁰ ≈ 2·10¹⁷, so the summed cost stays finite in f32 (paper: 0.5/0.4).
pub const MAX_C_OVER_SIGMA: f64 = 40.0;

/// Every bounded numeric field, by section.
pub const LIMITS: &[Limit] = &[
    count(
        "n_agents",
        1.0,
        1024.0,
        "memory, and the all-pairs metrics up to 64 agents (a neighbour grid above)",
    ),
    // sim
    real(
        "sim.sim_dt",
        1e-5,
        0.02,
        "above 0.02 s the attitude loop is unstable; below 10 µs a step needs too many substeps",
    ),
    real(
        "sim.ctrl_dt",
        1e-5,
        1.0,
        "a whole multiple of sim_dt; the loop needs updates well within a second",
    ),
    real(
        "sim.plan_dt",
        1e-5,
        10.0,
        "a whole multiple of ctrl_dt, with at most 5000 substeps per step",
    ),
    pos(
        "sim.episode_time",
        1e-5,
        1e6,
        "at most 10⁷ steps per episode",
    ),
    pos("sim.altitude", 0.0, ARENA, WHY_LEN),
    real(
        "sim.min_altitude",
        0.0,
        ARENA,
        "m; 3-D planning's floor clearance of the position reference, below termination.ceiling",
    ),
    real(
        "sim.heading",
        -1e3,
        1e3,
        "an angle in rad; larger values only lose precision",
    ),
    pos(
        "sim.max_rate",
        0.0,
        100.0,
        "body rates beyond 100 rad/s are far past any airframe",
    ),
    real("sim.motor_tau", 0.0, 1.0, "motor lag in s; 0 = off"),
    // gains
    pos(
        "gains.pos_bandwidth",
        0.0,
        100.0,
        "rad/s; the position loop must stay below the attitude loop",
    ),
    pos(
        "gains.att_bandwidth[]",
        0.0,
        1000.0,
        "rad/s; the RK4 step must resolve the loop",
    ),
    pos("gains.zeta", 0.0, 10.0, "damping ratio"),
    pos(
        "gains.rate_bandwidth",
        0.0,
        1000.0,
        "1/s; the RK4 step must resolve the loop",
    ),
    // cost (eqs. 7, 8, 11, 13)
    pos(
        "cost.rho",
        0.0,
        1e3,
        "target weight; with the arena's scale the cost stays finite in f32",
    ),
    real(
        "cost.sigma",
        1e-3,
        100.0,
        "m; with cost.c / cost.sigma <= 40 the repulsion weight stays finite",
    ),
    real(
        "cost.c",
        0.0,
        100.0,
        "m; with cost.c / cost.sigma <= 40 the repulsion weight stays finite",
    ),
    real("cost.lambda_min", 0.0, 1e6, "dead-band of the cost"),
    pos("cost.h_box", 0.0, 100.0, "m per planning period"),
    real("cost.h_min", 0.0, 100.0, "m per planning period"),
    pos("cost.h_max", 0.0, 100.0, "m per planning period"),
    // geometry
    pos("geometry.target_distance", 0.0, ARENA, WHY_LEN),
    pos("geometry.pair_distances[]", 0.0, 2.0 * ARENA, WHY_LEN),
    count(
        "geometry.neighbour_slots",
        0.0,
        64.0,
        "observation width (64 slots of 9 values)",
    ),
    // start
    pos("start.half_width", 0.0, ARENA, WHY_LEN),
    real(
        "start.min_separation",
        0.0,
        1e3,
        "m; the drones must fit in the start square",
    ),
    // target (every kind's fields)
    real("target.position[]", -ARENA, ARENA, WHY_LEN),
    real("target.waypoints[][]", -ARENA, ARENA, WHY_LEN),
    count("target.waypoints", 1.0, 10_000.0, "number of waypoints"),
    pos("target.interval", 0.0, 1e6, "s"),
    real("target.center[]", -ARENA, ARENA, WHY_LEN),
    real("target.radius", 0.0, ARENA, WHY_LEN),
    real("target.angular_speed", -100.0, 100.0, "rad/s"),
    real("target.start[]", -ARENA, ARENA, WHY_LEN),
    real("target.end[]", -ARENA, ARENA, WHY_LEN),
    real("target.speed", 0.0, 1e3, "m/s; faster than any drone"),
    pos(
        "target.tau",
        1e-3,
        1e6,
        "s; the random walk's time constant",
    ),
    // disturbance (SPEC §6)
    real(
        "disturbance.wind[]",
        -100.0,
        100.0,
        "m/s; hurricane force is 33 m/s",
    ),
    real("disturbance.wind_std", 0.0, 50.0, "m/s"),
    real(
        "disturbance.impulse_rate",
        0.0,
        1e3,
        "events per second per drone",
    ),
    real("disturbance.impulse_std", 0.0, 100.0, "m/s per kick"),
    real(
        "disturbance.gust_rate",
        0.0,
        1e3,
        "events per second per drone",
    ),
    real("disturbance.gust_accel", 0.0, 1e3, "m/s² (100 g)"),
    real("disturbance.gust_duration", 0.0, 1e6, "s"),
    // failures
    count("failures", 0.0, 4096.0, "number of scheduled failures"),
    count(
        "failures[].agent",
        0.0,
        1023.0,
        "an agent index below n_agents",
    ),
    real("failures[].time", 0.0, 1e6, "s"),
    // randomize
    real(
        "randomize.mass",
        0.0,
        0.5,
        "relative spread; the drone must still hover",
    ),
    real("randomize.inertia", 0.0, 0.5, "relative spread"),
    real(
        "randomize.thrust",
        0.0,
        0.4,
        "relative spread; the drone must still hover",
    ),
    // reward
    real(
        "reward.scale",
        0.0,
        1e3,
        "weight of the cost; the reward stays finite in f32",
    ),
    real(
        "reward.action_penalty",
        0.0,
        1e6,
        "the reward stays finite in f32",
    ),
    real(
        "reward.speed_penalty",
        0.0,
        1e6,
        "the reward stays finite in f32",
    ),
    real(
        "reward.collision_penalty",
        0.0,
        1e6,
        "the reward stays finite in f32",
    ),
    real(
        "reward.crash_penalty",
        0.0,
        1e6,
        "the reward stays finite in f32",
    ),
    // termination
    real("termination.crash_tilt_deg", 10.0, 180.0, "degrees"),
    pos("termination.arena_half_width", 0.0, ARENA, WHY_LEN),
    pos("termination.ceiling", 0.0, ARENA, WHY_LEN),
    pos("termination.landing_speed", 0.0, 100.0, "m/s"),
    pos("termination.failure_descent_speed", 0.0, 100.0, "m/s"),
    // communication (SPEC §10)
    pos("comm.range", 0.0, 2.0 * ARENA, WHY_LEN),
    real("comm.dropout", 0.0, 1.0, "a probability"),
    count(
        "comm.latency",
        0.0,
        crate::params::MAX_LATENCY as f64,
        "planning periods; the message history holds this many states per fleet",
    ),
    real("comm.range_noise", 0.0, 100.0, "m per axis"),
    // pso (eqs. 14–18)
    count(
        "pso.particles",
        1.0,
        10_000.0,
        "scratch memory; particles · iterations <= 10⁶",
    ),
    count(
        "pso.iterations",
        1.0,
        10_000.0,
        "run time; particles · iterations <= 10⁶",
    ),
    real(
        "pso.inertia",
        -10.0,
        10.0,
        "eq. 18 also bounds it unless pso.allow_divergent",
    ),
    real(
        "pso.b1",
        -10.0,
        10.0,
        "eq. 18 also bounds it unless pso.allow_divergent",
    ),
    real(
        "pso.b2",
        -10.0,
        10.0,
        "eq. 18 also bounds it unless pso.allow_divergent",
    ),
    real(
        "pso.settle",
        0.0,
        1.0,
        "fraction of cost.lambda_min; at 1 an agent holds as soon as it is in the dead-band",
    ),
    // apf
    real("apf.k_a", 0.0, 1e3, "gain"),
    real("apf.k_f", 0.0, 1e3, "gain"),
    real("apf.k_r", 0.0, 1e3, "gain"),
    pos("apf.rho0", 0.0, 1e3, "m"),
    pos("apf.gain_time", 0.0, 100.0, "s"),
    // mpc
    count("mpc.horizon", 1.0, 100.0, "QP size grows with the horizon"),
    pos("mpc.max_accel", 0.0, 1e3, "m/s²"),
    pos("mpc.max_speed", 0.0, 1e3, "m/s"),
    real("mpc.effort_weight", 0.0, 1e6, "QP conditioning"),
    real("mpc.trust_weight", 0.0, 1e6, "QP conditioning"),
    pos("mpc.slack_weight", 0.0, 1e9, "QP conditioning"),
    count(
        "mpc.scp_iterations",
        1.0,
        50.0,
        "run time: one QP per iteration per agent",
    ),
    count("mpc.reference_step", 1.0, 100.0, "at most mpc.horizon"),
    count("mpc.solver_max_iter", 1.0, 1000.0, "run time of one QP"),
];

/// `path` with every `[k]` index written `[]`, as in the table.
fn generic(path: &str) -> String {
    let mut out = String::with_capacity(path.len());
    let mut in_index = false;
    for ch in path.chars() {
        match ch {
            '[' => {
                in_index = true;
                out.push('[');
            }
            ']' => {
                in_index = false;
                out.push(']');
            }
            _ if in_index => {}
            _ => out.push(ch),
        }
    }
    out
}

/// The table's entry for `path` (indices ignored).
pub fn limit(path: &str) -> Option<&'static Limit> {
    let g = generic(path);
    LIMITS.iter().find(|l| l.path == g)
}

/// A number in short form for messages: 1e300, not 300 digits.
pub fn short(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || !v.is_finite() || (1e-4..1e7).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

impl Limit {
    /// The range as text: `(0, 0.02]`, `[1, 10000]`.
    pub fn range(&self) -> String {
        format!(
            "{}{}, {}]",
            if self.open_lo { "(" } else { "[" },
            short(self.lo),
            short(self.hi)
        )
    }

    fn holds(&self, v: f64) -> bool {
        v.is_finite() && (v > self.lo || (!self.open_lo && v == self.lo)) && v <= self.hi
    }
}

fn table_entry(path: &str) -> &'static Limit {
    // A missing entry is a programming error caught by the unit test below, never by a user.
    limit(path).unwrap_or_else(|| panic!("no limit for {path}"))
}

/// Check `v` against the table's range for `path`; the error names the field, its value, the
/// range and why.
pub fn check(path: &str, v: f64) -> Result<()> {
    let l = table_entry(path);
    if l.holds(v) {
        Ok(())
    } else {
        Err(Error::config(format!(
            "{path} = {} must be a finite number in {} ({})",
            short(v),
            l.range(),
            l.why
        )))
    }
}

/// [`check`] for a count or index.
pub fn check_count(path: &str, v: usize) -> Result<()> {
    let l = table_entry(path);
    // usize → f64 is exact up to 2⁵³, far beyond every bound.
    #[allow(clippy::cast_precision_loss)]
    let x = v as f64;
    if l.holds(x) {
        Ok(())
    } else {
        Err(Error::config(format!(
            "{path} = {v} must be a whole number in {} ({})",
            l.range(),
            l.why
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_entry_is_a_sane_range() {
        for l in LIMITS {
            assert!(l.lo < l.hi && l.lo.is_finite() && l.hi.is_finite(), "{l:?}");
            assert!(limit(l.path) == Some(l), "duplicate {}", l.path);
        }
    }

    #[test]
    fn checks_name_the_field_and_the_range_in_short_form() {
        let e = check("sim.sim_dt", 1e-300).unwrap_err().to_string();
        assert!(
            e.contains("sim.sim_dt = 1e-300") && e.contains("[1e-5, 0.02]"),
            "{e}"
        );
        let e = check("disturbance.wind[2]", f64::NAN)
            .unwrap_err()
            .to_string();
        assert!(e.contains("disturbance.wind[2] = NaN"), "{e}");
        assert!(check("disturbance.wind[2]", 3.0).is_ok());
        assert!(check("cost.rho", 0.0).is_err(), "open lower bound");
        assert!(check("cost.c", 0.0).is_ok(), "closed lower bound");
        let e = check_count("pso.particles", 1 << 40)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("1099511627776") && e.contains("[1, 10000]"),
            "{e}"
        );
        assert_eq!(short(1e300), "1e300");
        assert_eq!(short(0.005), "0.005");
        assert_eq!(short(-2.5e-9), "-2.5e-9");
    }
}
