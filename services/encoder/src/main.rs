//! `fastreg-encoder`: a thin main; the logic is `fastreg_encoder::run`, testable in-process.

use clap::Parser;

fn main() -> std::process::ExitCode {
    fastreg_messages::log::init();
    let r = fastreg_encoder::run(&fastreg_encoder::Args::parse());
    fastreg_messages::ipc::leave();
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("fastreg-encoder: {e:#}");
            std::process::ExitCode::from(fastreg_messages::exit_status(e.as_ref()))
        }
    }
}
