//! `actor`: a rollout actor process. Joins the learner at `--learner`, runs the work
//! orders it is given with the snapshots it publishes, and submits the records.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let options = transport::worker::ActorOptions::parse();
    cli::exit(transport::worker::main(&options))
}
