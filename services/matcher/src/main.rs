//! `fastreg-matcher`: a thin main; the logic is `fastreg_matcher::run`, testable in-process.

use clap::Parser;

fn main() -> std::process::ExitCode {
    fastreg_messages::log::init();
    let r = fastreg_matcher::run(&fastreg_matcher::Args::parse());
    fastreg_messages::ipc::leave();
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("fastreg-matcher: {e:#}");
            std::process::ExitCode::from(fastreg_messages::exit_status(e.as_ref()))
        }
    }
}
