#!/usr/bin/env bash
# The whole test suite, as CI runs it: set-up (libtorch into .venv, once), formatting, one
# build of every target with clippy's lints in the `ci` profile (the release profile at -O1:
# Cargo.toml), every test from that build, then the deployment's checks (manifests, the
# image, the cluster test). Arguments go to the test
# runner (`cargo nextest run`, or `cargo test` where nextest is not installed) and skip the
# deployment's checks.
set -euo pipefail
started=$SECONDS
phase_start=$SECONDS
# Prints how long the phase that just ended took (the set-up breakdown in docs/results/setup.md).
phase() { echo "test.sh: $1 took $((SECONDS - phase_start)) s" >&2; phase_start=$SECONDS; }
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
phase setup
# The deployment's checks that wait on the network or the disk more than on the CPU run in
# the background beside the build and the tests: the manifests' validation (a pip install,
# then offline schema checks) from here, the cluster test's image once the binaries exist.
# Their output is shown when they are waited for; a failure fails the suite.
deploy_checks=$([ $# -eq 0 ] && echo 1 || true)
bg_pids=()
image="envdrop-cluster-test:suite-$$-$(date +%s)"
image_built=
cleanup() {
  local rc=$?
  for pid in "${bg_pids[@]}"; do kill "$pid" 2>/dev/null || true; done
  # The cluster test removes the image it was given; this is for a suite that stopped first.
  [ -n "$image_built" ] && docker image rm -f "$image" >/dev/null 2>&1 || true
  rm -f target/validate.log target/image.log
  exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT TERM
# Waits for a background check and shows what it printed; fails the suite if it failed.
wait_bg() { # pid, log, what
  if ! wait "$1"; then cat "$2" >&2; echo "test.sh: $3 failed" >&2; exit 1; fi
  cat "$2" >&2
}
if [ -n "$deploy_checks" ]; then
  mkdir -p target
  bash deploy/validate.sh >target/validate.log 2>&1 &
  validate_pid=$!; bg_pids+=("$validate_pid")
fi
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
# Clippy lints inside the one build: clippy-driver is the workspace crates' compiler
# (it runs clippy's lints, then compiles as rustc does), with `-D warnings` as `cargo clippy --
# -D warnings` passes it. The same lints on the same targets as `cargo clippy --profile ci
# --all-targets`, without compiling every dependency once more in check mode. Exported, so the
# tests and the image's build below reuse these artifacts (the wrapper is part of cargo's
# fingerprint). Dependencies are compiled by plain rustc, as under `cargo clippy`.
CLIPPY_DRIVER="$(dirname "$(rustup which cargo 2>/dev/null || command -v cargo)")/clippy-driver"
[ -x "$CLIPPY_DRIVER" ] || CLIPPY_DRIVER="$(command -v clippy-driver || true)"
[ -n "$CLIPPY_DRIVER" ] || { echo "test.sh: clippy-driver not found (rustup component add clippy)" >&2; exit 1; }
export RUSTC_WORKSPACE_WRAPPER="$CLIPPY_DRIVER"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
cargo build --profile ci --all-targets
phase "clippy and build of every target"
if [ -n "$deploy_checks" ] && command -v docker >/dev/null && docker info >/dev/null 2>&1; then
  image_built=1
  bash deploy/build-image.sh --profile ci --tag "$image" >target/image.log 2>&1 &
  image_pid=$!; bg_pids+=("$image_pid")
fi
# cargo-nextest runs every test in its own process, as many at once as there are cores,
# across all test binaries (`cargo test` runs the binaries one after another); the same
# tests from the same build. Where it is not installed, `cargo test`.
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --cargo-profile ci --no-fail-fast "$@"
else
  echo "test.sh: cargo-nextest not installed: running the tests with cargo test (slower)" >&2
  cargo test --profile ci --no-fail-fast "$@"
fi
phase tests
# The deployment: manifests and Compose file validated offline, then the image built and
# the cluster test run on it (containers on a private network). Only for the whole suite.
if [ -n "$deploy_checks" ]; then
  wait_bg "$validate_pid" target/validate.log "deploy validation"
  if [ -n "$image_built" ]; then
    wait_bg "$image_pid" target/image.log "the cluster test's image build"
    phase "waiting for deploy validation and the image (built in the background)"
    bash deploy/test-cluster.sh --profile ci --image "$image"
  else
    phase "waiting for deploy validation (in the background)"
    bash deploy/test-cluster.sh --profile ci
  fi
  image_built=
  phase "cluster test"
fi
echo "test.sh: all done in $((SECONDS - started)) s" >&2
