//! `fastreg-ingest`: a thin main; the logic is `fastreg_ingest::run`, testable in-process.

use clap::Parser;

fn main() -> std::process::ExitCode {
    fastreg_messages::log::init();
    let r = fastreg_ingest::run(&fastreg_ingest::Args::parse());
    fastreg_messages::ipc::leave();
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("fastreg-ingest: {e:#}");
            std::process::ExitCode::from(fastreg_messages::exit_status(e.as_ref()))
        }
    }
}
