//! What every binary of the workspace shares and no library should: logging set-up and
//! the exit status of a run that failed. Must stay free of the world and the models.

use anyhow::Result;
use tracing_subscriber::filter::{LevelFilter, Targets};

/// Logs to stderr (`RUST_LOG` filters, default info), coloured only on a terminal: the
/// set-up every binary of the workspace shares. A closed stderr loses the log, never the
/// process (tracing's own report of a failed write would panic in `eprintln!`).
///
/// `RUST_LOG` holds comma-separated `level` and `target=level` directives, e.g.
/// `info,transport::worker=debug`; one that cannot be read is reported and the default kept.
pub fn init_tracing() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let (filter, bad) = log_filter(std::env::var("RUST_LOG").ok().as_deref());
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .log_internal_errors(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    tracing_subscriber::registry().with(fmt).with(filter).init();
    if let Some(error) = bad {
        tracing::warn!("RUST_LOG not understood ({error}): logging at info");
    }
}

/// The log filter of a `RUST_LOG` value (info where unset or empty), and why a value was
/// refused (then info).
fn log_filter(value: Option<&str>) -> (Targets, Option<String>) {
    let info = || Targets::new().with_default(LevelFilter::INFO);
    match value.map(str::trim).filter(|v| !v.is_empty()) {
        None => (info(), None),
        Some(v) => match v.parse::<Targets>() {
            Ok(targets) => (targets, None),
            Err(e) => (info(), Some(format!("{v:?}: {e}"))),
        },
    }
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
