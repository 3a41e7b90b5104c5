//! `fastreg-fusion`: a thin main; the logic is `fastreg_fusion::run`, testable in-process.

use clap::Parser;

fn main() -> std::process::ExitCode {
    fastreg_messages::log::init();
    let r = fastreg_fusion::run(&fastreg_fusion::Args::parse());
    fastreg_messages::ipc::leave();
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("fastreg-fusion: {e:#}");
            std::process::ExitCode::from(fastreg_messages::exit_status(e.as_ref()))
        }
    }
}
