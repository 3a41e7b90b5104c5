//! `fastreg`: the command-line tool of the FastReg point-cloud registration stack.

use clap::Parser;

mod cli;
mod cmd;
mod plot;

fn main() -> std::process::ExitCode {
    let args = cli::Cli::parse();
    match cmd::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fastreg: error: {e:#}");
            // EX_CONFIG when a configuration error stopped it (a fleet's service manager reads it)
            std::process::ExitCode::from(fastreg_messages::exit_status(e.as_ref()))
        }
    }
}
