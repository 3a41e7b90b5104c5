//! `fastreg-link`: a thin main; the logic is `fastreg_link::run`, testable in-process.

use clap::Parser;

fn main() -> std::process::ExitCode {
    fastreg_messages::log::init();
    let r = fastreg_link::run(&fastreg_link::Args::parse());
    fastreg_messages::ipc::leave();
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("fastreg-link: {e:#}");
            std::process::ExitCode::from(fastreg_messages::exit_status(e.as_ref()))
        }
    }
}
