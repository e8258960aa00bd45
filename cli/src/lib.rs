//! What every binary of the workspace shares and no library should: logging set-up and
//! the exit status of a run that failed. Must stay free of the world and the models.

use anyhow::Result;

/// Logs to stderr (`RUST_LOG` filters, default info), coloured only on a terminal: the
/// set-up every binary of the workspace shares. A closed stderr loses the log, never the
/// process (tracing's own report of a failed write would panic in `eprintln!`).
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .log_internal_errors(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
}

/// A binary's exit: the error and its causes on stderr, status 1.
pub fn exit(result: Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
