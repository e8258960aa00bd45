#!/usr/bin/env bash
# The whole test suite, as CI runs it: set-up (libtorch into .venv, once), lints,
# release build of every binary, then every test in release mode.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
cargo fmt --all --check
cargo clippy --release --all-targets -- -D warnings
cargo build --release --bins
cargo test --release "$@"
