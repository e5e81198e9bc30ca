use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    // Before anything else, and before libtorch's thread pool exists (see `threads`).
    cos_grf::threads::ensure_passive_wait();
    match cos_grf::cli::run(cos_grf::cli::Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => match err.downcast_ref::<cos_grf::stop::Stopped>() {
            Some(stopped) => {
                eprintln!("{stopped}");
                ExitCode::from(stopped.exit_code())
            }
            None => {
                eprintln!("error: {err:#}");
                ExitCode::FAILURE
            }
        },
    }
}
