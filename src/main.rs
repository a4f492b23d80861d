//! The `lgaa` command line.

mod bench;

const USAGE: &str = "usage: lgaa <command>

commands:
  bench ops [--runs N] [--case NAME]   engine op timings as JSON lines (median of N runs, 2 threads)
";

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("bench") => bench::main(&args[1..]),
        Some("-h" | "--help") | None => {
            print!("{USAGE}");
            Ok(())
        }
        Some(other) => Err(format!("unknown command `{other}`\n\n{USAGE}")),
    };
    if let Err(e) = result {
        eprintln!("lgaa: {e}");
        std::process::exit(2);
    }
}
