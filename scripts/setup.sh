#!/usr/bin/env bash
# Shared set-up for the README's two commands: installs what the build needs into folders
# inside the project (git ignores them) and exports the variables the build reads.
# Idempotent: a second run downloads and rebuilds nothing it already has.
# Source it: `. scripts/setup.sh`. It leaves the caller's shell options alone and
# returns non-zero when the install fails.

ENVDROP_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ENVDROP_ROOT

# libtorch, pinned for tch 0.26: torch 2.13.0 as the lean CPU set (the torch wheel without
# its dependencies, plus the CUDA runtime and CUPTI wheels that libtorch_cpu links against).
TORCH_VERSION=2.13.0
VENV="$ENVDROP_ROOT/.venv"
TORCH_DIR="$VENV/lib/python3.11/site-packages/torch"
STAMP="$VENV/.libtorch-$TORCH_VERSION"
if [ ! -f "$STAMP" ]; then
  echo "setup: installing libtorch $TORCH_VERSION into .venv (once)" >&2
  python3 -m venv "$VENV" || return 1
  "$VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps \
    "torch==$TORCH_VERSION" nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85 || return 1
  [ -f "$TORCH_DIR/lib/libtorch_cpu.so" ] || { echo "setup: libtorch_cpu.so missing under $TORCH_DIR/lib" >&2; return 1; }
  touch "$STAMP"
fi
# A GPU user asks for the CUDA libraries too: `ENVDROP_TORCH=cuda bash scripts/run.sh`
# installs the same torch wheel with its dependencies (the nvidia-* CUDA 13 wheels, a few
# GB), so `--device cuda` finds cuBLAS, cuDNN and the rest. Same libtorch, so nothing is
# rebuilt; the CPU path keeps working.
if [ "${ENVDROP_TORCH:-cpu}" = cuda ] && [ ! -f "$STAMP-cuda" ]; then
  echo "setup: installing torch $TORCH_VERSION with its CUDA dependencies into .venv (once)" >&2
  "$VENV/bin/pip" install --quiet --disable-pip-version-check "torch==$TORCH_VERSION" || return 1
  touch "$STAMP-cuda"
elif [ "${ENVDROP_TORCH:-cpu}" != cpu ] && [ "${ENVDROP_TORCH:-cpu}" != cuda ]; then
  echo "setup: ENVDROP_TORCH=$ENVDROP_TORCH: expected cpu or cuda" >&2
  return 1
fi
export LIBTORCH="$TORCH_DIR"
nvidia_libs=$(find "$VENV/lib/python3.11/site-packages/nvidia" -maxdepth 3 -type d -name lib 2>/dev/null | tr '\n' ':')
export LD_LIBRARY_PATH="$TORCH_DIR/lib:${nvidia_libs}${LD_LIBRARY_PATH:-}"
# libtorch uses every core by default; on small machines two heavy pools fight.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
