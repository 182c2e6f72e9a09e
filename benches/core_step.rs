//! Pure-Rust throughput of `Batch::step` (no Python): agent-steps/s and drone-substeps/s.
//! `cargo bench --bench core_step -- [fleets] [threads] [steps] [n_agents] [--digest] [--f64|--f32] [--sim-dt=S]` (n = 3
//! by default, the scenario's geometry for n). The Python benchmark `benches/bench_core.py`
//! measures the user-facing path; this one isolates the core.
//!
//! `--digest` also prints an FNV-1a hash of every observation, reward and position of the
//! timed steps: equal on every SIMD level and architecture (the results do not depend on the
//! kernel), which is how the aarch64 build is compared with x86-64's under emulation. The
//! hashing runs inside the timed loop, so time a run without `--digest`. `--f64` or
//! `--f32` sets `sim.precision`, otherwise the default (f32) runs; `--sim-dt=0.02` sets the
//! physics step (5 ms by default).

use std::time::Instant;

use _core::{AutoReset, Batch, Config, OwnedOutputs};
use rand::{RngExt, SeedableRng};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let fleets = args.first().copied().unwrap_or(1024);
    let threads = args.get(1).copied().unwrap_or(1);
    let steps = args.get(2).copied().unwrap_or(100);
    let n_agents = args.get(3).copied().unwrap_or(3);
    let digest = std::env::args().any(|a| a == "--digest");
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |bytes: &[u8]| {
        for b in bytes {
            hash = (hash ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
        }
    };
    let mut cfg: Config = _core::scenario::config("fixed_target", n_agents).unwrap();
    for a in std::env::args() {
        match a.as_str() {
            "--f64" => cfg.sim.precision = _core::simd::Precision::F64,
            "--f32" => cfg.sim.precision = _core::simd::Precision::F32,
            _ => {}
        }
    }
    // `--sim-dt=<s>` sets the physics (and controller) step: timing 20, 10 and 5 ms apart
    // separates the cost of a substep from the step's fixed work.
    for a in std::env::args() {
        if let Some(v) = a.strip_prefix("--sim-dt=") {
            let dt: f64 = v.parse().expect("--sim-dt=<seconds>");
            cfg.sim.sim_dt = dt;
            cfg.sim.ctrl_dt = dt;
        }
    }
    let mut b = Batch::new(cfg, fleets, 1, Some(threads), AutoReset::NextStep).unwrap();
    let mut out = OwnedOutputs::new(b.num_fleets(), b.dims());
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0);
    let n = fleets * b.shared.n() * b.shared.act_dim;
    let actions: Vec<f32> = (0..n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    for _ in 0..5 {
        b.step(&actions, &mut out.view()).unwrap();
    }
    let mut rates = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..steps {
            b.step(&actions, &mut out.view()).unwrap();
            if digest {
                let f32s = out
                    .obs
                    .iter()
                    .chain(&out.reward)
                    .flat_map(|x| x.to_le_bytes());
                feed(&f32s.collect::<Vec<u8>>());
                feed(
                    &out.position
                        .iter()
                        .flat_map(|x| x.to_le_bytes())
                        .collect::<Vec<u8>>(),
                );
            }
        }
        rates.push((fleets * b.shared.n() * steps) as f64 / t.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    let med = rates[rates.len() / 2];
    println!(
        "fleets={fleets} threads={threads} agent-steps/s={med:.0} drone-substeps/s={:.0}",
        med * b.shared.timing.substeps as f64
    );
    if digest {
        println!(
            "digest={hash:016x} simd={} precision={:?}",
            _core::simd::level().name(),
            b.shared.cfg.sim.precision
        );
    }
}
