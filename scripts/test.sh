#!/usr/bin/env bash
# The whole test suite, as CI runs it: set-up (libtorch into .venv, once), formatting, one
# release build of every target with clippy's lints, every test in release mode, then the
# deployment's checks (manifests, the image, the cluster test). Arguments go to `cargo test`
# and skip the deployment's checks.
set -euo pipefail
started=$SECONDS
phase_start=$SECONDS
# Prints how long the phase that just ended took (the set-up breakdown in docs/results/setup.md).
phase() { echo "test.sh: $1 took $((SECONDS - phase_start)) s" >&2; phase_start=$SECONDS; }
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
phase setup
cargo fmt --all --check
# The records and the wire build without libtorch (and the records without tonic).
for crate in records proto; do
  if cargo tree -p "$crate" -e normal,build --prefix none | grep -qE '^(tch|torch-sys) '; then
    echo "test.sh: $crate depends on libtorch" >&2; exit 1
  fi
done
if cargo tree -p records -e normal,build --prefix none | grep -qE '^(tonic|prost) '; then
  echo "test.sh: records depends on the wire" >&2; exit 1
fi
phase "fmt and dependency checks"
# Clippy lints inside the one release build: clippy-driver is the workspace crates' compiler
# (it runs clippy's lints, then compiles as rustc does), with `-D warnings` as `cargo clippy --
# -D warnings` passes it. The same lints on the same targets as `cargo clippy --release
# --all-targets`, without compiling every dependency once more in check mode. Exported, so the
# tests and the image's build below reuse these artifacts (the wrapper is part of cargo's
# fingerprint). Dependencies are compiled by plain rustc, as under `cargo clippy`.
CLIPPY_DRIVER="$(dirname "$(rustup which cargo 2>/dev/null || command -v cargo)")/clippy-driver"
[ -x "$CLIPPY_DRIVER" ] || CLIPPY_DRIVER="$(command -v clippy-driver || true)"
[ -n "$CLIPPY_DRIVER" ] || { echo "test.sh: clippy-driver not found (rustup component add clippy)" >&2; exit 1; }
export RUSTC_WORKSPACE_WRAPPER="$CLIPPY_DRIVER"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
cargo build --release --all-targets
phase "clippy and release build of every target"
cargo test --release --no-run "$@"
phase "test build"
cargo test --release "$@"
phase tests
# The deployment: manifests and Compose file validated offline, then the image built and
# the cluster test run on it (containers on a private network). Only for the whole suite.
if [ $# -eq 0 ]; then
  bash deploy/validate.sh
  phase "deploy validation"
  bash deploy/test-cluster.sh
  phase "cluster test"
fi
echo "test.sh: all done in $((SECONDS - started)) s" >&2
