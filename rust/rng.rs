//! Seeded random streams. Every stream is derived from (seed, fleet, agent, purpose) by a
//! SplitMix64 hash, so a fleet's randomness never depends on how fleets are spread over
//! threads, and the planner's draws never shift the disturbance sequence.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The generator behind every stream.
pub type Rng = Xoshiro256PlusPlus;

/// What a stream is used for; part of its key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Start positions, target walk, per-episode wind, randomised parameters.
    Scenario = 1,
    /// One agent's impulses and gusts.
    Disturbance = 2,
    /// One agent's planner (PSO particles).
    Planner = 3,
    /// Sampling actions (e.g. random actions in benchmarks).
    Action = 4,
    /// The communication model's counter-based draws (a key, see [`key`]).
    Comm = 5,
}

#[inline]
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The stream for `purpose` of agent `agent` (use `u64::MAX` for fleet-wide streams) in fleet
/// `fleet`, under the user's `seed`.
pub fn stream(seed: u64, fleet: u64, agent: u64, purpose: Stream) -> Rng {
    Rng::seed_from_u64(key(seed, fleet, agent, purpose))
}

/// The 64-bit key of (seed, fleet, agent, purpose), for counter-based draws.
pub fn key(seed: u64, fleet: u64, agent: u64, purpose: Stream) -> u64 {
    let mut k = splitmix(seed);
    k = splitmix(k ^ fleet);
    k = splitmix(k ^ agent);
    splitmix(k ^ purpose as u64)
}

/// A uniform draw in [0, 1) that is a pure function of `key` and the counters `a`, `b`, `c`.
#[inline]
pub fn unit(key: u64, a: u64, b: u64, c: u64) -> f64 {
    let h = splitmix(splitmix(splitmix(key ^ a) ^ b) ^ c);
    // The top 53 bits as a fraction, as rand does for f64.
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The communication key of a fleet's next episode (a SplitMix64 increment of the last one).
/// The comm draws are hashes of (key, step, receiver, sender) and the step count restarts with
/// each episode, so without a new key every episode of a fleet would lose the same links at the
/// same steps.
pub fn next_episode(comm: u64) -> u64 {
    comm.wrapping_add(0x9E37_79B9_7F4A_7C15)
}

/// Fleet-wide agent index for `stream`.
pub const FLEET: u64 = u64::MAX;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: f64 = stream(7, 3, 1, Stream::Planner).random();
        let b: f64 = stream(7, 3, 1, Stream::Planner).random();
        let c: f64 = stream(7, 3, 2, Stream::Planner).random();
        let d: f64 = stream(7, 3, 1, Stream::Disturbance).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }
}
