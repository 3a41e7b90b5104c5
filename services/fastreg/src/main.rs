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
            std::process::ExitCode::FAILURE
        }
    }
}
