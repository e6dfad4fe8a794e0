//! Runs a scenario in the built-in macroscopic traffic model with the re-planner and prints what
//! the fleet did; the result folder is what `marvin run --traffic macro --policy replan` writes.
//!
//! ```text
//! cargo run --release --example run_scenario -- scenarios/krems.toml
//! ```

use marvin::policy::Method;
use marvin::run::{run, RunOptions, RunResult};
use marvin::scenario::{Backend, Scenario};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let file: PathBuf = std::env::args_os()
        .nth(1)
        .map_or_else(|| "scenarios/krems.toml".into(), PathBuf::from);

    // A scenario file names its region, fleet and policy; any method can stand in for the
    // policy it names.
    let mut scenario = Scenario::load(&file)?;
    scenario.override_policy(Some(&Method::Replan), None)?;

    // The result folder: summary.json, routes (CSV, GeoJSON, GPX), coverage and a map.
    let out = std::env::temp_dir().join(format!("marvin-example-{}", scenario.name));
    let opts = RunOptions::new(&out, &marvin::viz::Plotters);

    match run(&scenario, Backend::MACRO, &opts)? {
        RunResult::Ended(s) => println!(
            "{}: {} — coverage {:.1}%, {:.2} fleet-hours, makespan {:.2} h; results in {}",
            scenario.name,
            s.status,
            100.0 * s.coverage,
            s.fleet_cost_h,
            s.makespan_h,
            out.display()
        ),
        RunResult::Aborted(e) => {
            println!("{}: aborted ({e}); see {}", scenario.name, out.display())
        }
    }
    Ok(())
}
