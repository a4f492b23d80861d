//! `lgaa-train --config FILE.toml [--resume auto|DIR] [--set key=value …]`: trains LGAA on a
//! G-buffer dataset (see [`lgaa_train::cli`]).

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if let Err(e) = lgaa_train::cli::run(&args) {
        eprintln!("lgaa-train: {e}");
        std::process::exit(2);
    }
}
