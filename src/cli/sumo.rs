//! `marvin sumo`: set up and check the SUMO side of the co-simulation.

use clap::Subcommand;
use marvin::sumo::{self, SUMO_VERSION};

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
    }
}
