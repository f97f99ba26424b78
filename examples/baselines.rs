//! The Cramér-Rao bound and the classical RSS baselines of a scenario over
//! several seeds, as one JSON object:
//!
//! `cargo run --release --example baselines -- [SCENARIO.toml] [RUNS]`
//!
//! (default: the built-in paper scenario, 20 runs, seeds seed..seed+RUNS-1).

use emloc::eval::{baselines, crlb, twin};
use emloc::model::scenario::Scenario;
use rayon::prelude::*;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let s = match args.first() {
        Some(p) => Scenario::from_file(p)?,
        None => Scenario::paper(),
    };
    let runs: u64 = args.get(1).map(|r| r.parse()).transpose()?.unwrap_or(20);
    let start = std::time::Instant::now();
    let per_run: Vec<baselines::Baselines> = (0..runs)
        .into_par_iter()
        .map(|r| baselines::run_all(&s, &twin::simulate(&s, s.seed + r)))
        .collect();
    let b = crlb::bound(&s);
    let out = serde_json::json!({
        "scenario": s.name,
        "runs": runs,
        "crlb_x_m": b.x_m,
        "crlb_y_m": b.y_m,
        "crlb_amplitude_rel": b.amplitude_rel,
        "crlb_velocity_mps": b.velocity_mps,
        "baselines": baselines::summarise(&per_run),
        "seconds": start.elapsed().as_secs_f64(),
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
