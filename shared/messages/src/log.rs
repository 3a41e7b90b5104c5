//! One logging setup for every fleet process: `tracing` to stderr, filtered by `RUST_LOG` (default
//! `info`). Each unit of work runs in a debug-level span (`ingest`, `encode`, `match`, `fuse`); with
//! `RUST_LOG=debug` every span's close is logged with its busy and idle time. Colours only on a
//! terminal (log files stay plain text) and never with `NO_COLOR` set.

pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_span_events(tracing_subscriber::fmt::format::FmtSpan::CLOSE)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none())
        .try_init();
}
