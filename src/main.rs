use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    match cos_grf::cli::run(cos_grf::cli::Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
