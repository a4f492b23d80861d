//! `lgaa-train --config FILE.toml [--resume auto|DIR] [--set key=value …] [--print-config]`:
//! trains LGAA on a G-buffer dataset (see [`lgaa_train::cli`]). Usage errors exit with status 2
//! (clap's), as do failures of the run.

use clap::Parser;

fn main() {
    let args = lgaa_train::cli::TrainArgs::parse();
    lgaa_train::logging::init("lgaa-train");
    if let Err(e) = lgaa_train::cli::run_with(&args) {
        eprintln!("lgaa-train: {e}");
        std::process::exit(2);
    }
}
