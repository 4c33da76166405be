//! The `pwm` binary: parse the command line, run, and turn every error into one line on
//! stderr and a non-zero exit code (never a panic backtrace for bad input).

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = pwm::cli::Cli::parse();
    match pwm::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
