//! Pure-Rust PSO plans/s (80 particles × 30 iterations, 3 agents) from start-of-episode
//! observations, where no plan is cut short by the dead-band. `cargo bench --bench pso_plan`.
//! `benches/bench_pso.py` measures the Python path and the pyswarms ratio.

use std::time::Instant;

use _core::planner::{self, LocalView, PlannerKind};
use _core::{AutoReset, Batch, Config};

fn main() {
    let kind = match std::env::args().nth(1).as_deref() {
        Some("apf") => PlannerKind::Apf,
        Some("mpc") => PlannerKind::Mpc,
        _ => PlannerKind::Pso,
    };
    let b = Batch::new(Config::default(), 200, 0, Some(1), AutoReset::Disabled).unwrap();
    let layout = b.shared.layout;
    let o = layout.dim();
    let views: Vec<LocalView> = b
        .fleets
        .iter()
        .flat_map(|f| {
            f.res
                .obs
                .chunks(o)
                .map(|r| LocalView::from_obs(r, &layout))
                .collect::<Vec<_>>()
        })
        .collect();
    let p = planner::build(kind, &b.shared.planner).unwrap();
    let mut rng = _core::rng::stream(0, 0, 0, _core::rng::Stream::Planner);
    let mut sink = 0.0;
    for v in &views {
        sink += p.plan(v, &mut rng).x;
    }
    let mut rates = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        for v in &views {
            sink += p.plan(v, &mut rng).x;
        }
        rates.push(views.len() as f64 / t.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    println!(
        "{kind:?}: {:.0} plans/s (1 thread; checksum {sink:.3})",
        rates[2]
    );
}
