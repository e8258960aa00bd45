#!/usr/bin/env bash
# The whole test suite, as CI runs it: set-up (libtorch into .venv, once), lints,
# release build of every binary, then every test in release mode.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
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
cargo clippy --release --all-targets -- -D warnings
cargo build --release --bins
cargo test --release "$@"
