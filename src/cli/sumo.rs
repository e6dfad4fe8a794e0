//! `marvin sumo`: set up and check the SUMO side of the co-simulation.

use anyhow::Context;
use clap::Subcommand;
use marvin::scenario::Scenario;
use marvin::sumo::{self, calibrate, travel_time, SUMO_VERSION};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum SumoCmd {
    /// Create `.venv/` with the pinned eclipse-sumo and libsumo (or `$MARVIN_VENV`).
    Setup {
        /// Python interpreter to create the venv with (the one marvin embeds: same minor version).
        #[arg(long, default_value = "python3")]
        python: String,
    },
    /// Report the versions and paths the co-simulation would use.
    Doctor,
    /// Find the highest background demand the scenario's region carries under SUMO: short runs
    /// of the background traffic alone at rising rates, judged by teleports, blocked entries
    /// and a growing queue (docs/scenarios.md, "Background demand"). Writes calibration.json,
    /// calibration.md and calibration.png, and prints the `demand = ...` line for the scenario.
    Calibrate(CalibrateArgs),
    /// Fit the travel-time model a scenario with `expect = "learned"` plans by
    /// (docs/design.md §12, "Expected travel times") on the travel-times.csv of SUMO result
    /// folders, and print each scenario's error with that scenario left out of the fit.
    FitTravelTime(FitArgs),
}

#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Result folders of SUMO runs (each holds travel-times.csv).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// The model file to write (default: sumo/travel-time.json in the models folder). An
    /// existing file is replaced only if it is a travel-time model.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// The scenario file.
    scenario: PathBuf,
    /// Background seeds: a rate counts as flowing only if it flows on every one (default: the
    /// scenario's `traffic.seed`).
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Simulated seconds of filling before the measured window.
    #[arg(long, default_value_t = calibrate::FILL_S)]
    fill_s: f64,
    /// Simulated seconds measured (default: the scenario's `max_time_s`, as long as a run).
    #[arg(long)]
    window_s: Option<f64>,
    /// Output folder (default: the scenario's result folder with `-calibrate` appended).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print calibration.json to stdout instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: SumoCmd) -> anyhow::Result<()> {
    let found = marvin::project::venv();
    let venv = &found.path;
    match cmd {
        SumoCmd::Setup { python } => {
            sumo::setup(venv, &python)?;
            println!("SUMO {SUMO_VERSION} ready in {}", venv.display());
            Ok(())
        }
        SumoCmd::Doctor => {
            println!("venv:            {found}");
            println!("pinned version:  {SUMO_VERSION}");
            let (install, v) =
                sumo::probe(venv).map_err(|e| anyhow::anyhow!("{e}\n(run `marvin sumo setup`)"))?;
            println!("site-packages:   {}", install.site_packages.display());
            println!("SUMO_HOME:       {}", install.sumo_home.display());
            println!(
                "netconvert:      {}",
                install.binary("netconvert").display()
            );
            println!("libsumo:         {} ({})", v.libsumo, v.libsumo_path);
            println!("SUMO:            {}", v.sumo);
            println!("embedded Python: {}", v.python);
            if let Some(p) = &install.venv_python {
                println!("venv Python:     {p}");
            }
            if v.libsumo != SUMO_VERSION {
                anyhow::bail!(
                    "libsumo {} does not match the pinned {SUMO_VERSION}: run `marvin sumo setup`",
                    v.libsumo
                );
            }
            println!("ok");
            Ok(())
        }
        SumoCmd::Calibrate(a) => run_calibrate(a),
        SumoCmd::FitTravelTime(a) => run_fit(a),
    }
}

fn run_fit(a: FitArgs) -> anyhow::Result<()> {
    let out = a.out.unwrap_or_else(marvin::scenario::Expect::model_file);
    if out.exists() {
        travel_time::TravelTimeModel::load(&out).with_context(|| {
            format!(
                "{} exists and is not a travel-time model; marvin replaces only its own \
                 model files (choose another --out)",
                out.display()
            )
        })?;
    }
    let model = travel_time::fit(&a.runs)?;
    println!(
        "{:<12} {:>8} {:>10} {:>10} {:>10}",
        "held out", "segments", "free flow", "constant", "model"
    );
    for h in &model.held_out {
        println!(
            "{:<12} {:>8} {:>10.4} {:>10.4} {:>10.4}",
            h.scenario, h.segments, h.free_flow, h.constant, h.model
        );
    }
    println!("(mean squared error of the log slowdown, each scenario left out of the fit)");
    let rows: usize = model.trained_on.values().sum();
    println!(
        "fitted on {rows} segments of {} runs: mean slowdown {:.3}",
        model.trained_on.len(),
        model.intercept.exp()
    );
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(&model)?;
    marvin::fsutil::write_atomic(&out, format!("{text}\n").as_bytes())?;
    println!("wrote {}", out.display());
    Ok(())
}

fn run_calibrate(a: CalibrateArgs) -> anyhow::Result<()> {
    let sc = Scenario::load(&a.scenario)?;
    let window_s = a.window_s.unwrap_or(sc.traffic.max_time_s);
    for (flag, v) in [("--fill-s", a.fill_s), ("--window-s", window_s)] {
        if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
            anyhow::bail!("{flag} must be in (0, 86400] seconds, got {v}");
        }
    }
    let seeds = if a.seeds.is_empty() {
        vec![sc.traffic.seed]
    } else {
        a.seeds.clone()
    };
    let out = match &a.out {
        Some(o) => o.clone(),
        None => sc.sibling_dir("-calibrate"),
    };
    let opts = marvin::run::RunOptions {
        progress: !marvin::progress::quiet(),
        ..marvin::run::RunOptions::new(&out, &marvin::viz::Plotters)
    };
    let cal = calibrate::Options {
        fill_s: a.fill_s,
        window_s,
        ..calibrate::Options::for_scenario(&sc, seeds)
    };
    let found = marvin::run::calibrate(&sc, &opts, &cal)
        .with_context(|| format!("calibrating {}", a.scenario.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&found)?);
        return Ok(());
    }
    for t in &found.trials {
        println!(
            "{:>6.1}/lane-km {:>6.0}/h  seed {:<3} {}",
            t.per_lane_km, t.vehicles_per_hour, t.seed, t.verdict
        );
    }
    println!("{}", calibrate::found_line(&found));
    println!("details: {}", out.join("calibration.md").display());
    Ok(())
}
