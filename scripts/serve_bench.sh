#!/usr/bin/env bash
# Loads `evaluator serve` at 1 and 64 concurrent clients and prints what `evaluator load`
# measures, plus the server's mean model-step time per batch size from its metrics.
# Usage: scripts/serve_bench.sh CHECKPOINT DATA_DIR SPLIT [FEATURES]
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
. "$here/scripts/setup.sh"
checkpoint=$1 data=$2 split=$3 features=${4:-}
bin="$here/target/release"
log=$(mktemp)
args=(serve --checkpoint "$checkpoint" --data-dir "$data" --listen 127.0.0.1:0
  --metrics-addr 127.0.0.1:0 --threads 1 --max-batch 64)
[ -n "$features" ] && args+=(--features "$features")
"$bin/evaluator" "${args[@]}" 2>"$log" >/dev/null &
server=$!
trap 'kill $server 2>/dev/null || true; rm -f "$log"' EXIT
for _ in $(seq 600); do grep -q "navigator listening on" "$log" && break; sleep 0.1; done
addr=$(grep -o "navigator listening on [0-9.:]*" "$log" | awk '{print $4}')
metrics=$(grep -o "metrics on http://[0-9.:]*" "$log" | awk '{print $3}')
url="http://$addr"
# Sums of the server's step-time and batch-size histograms: "seconds steps rows".
scrape() {
  curl -s "$metrics/metrics" | awk '
    /^envdrop_navigator_model_step_seconds_sum/ {s=$2}
    /^envdrop_navigator_model_step_seconds_count/ {n=$2}
    /^envdrop_navigator_batch_size_sum/ {r=$2}
    END {print s+0, n+0, r+0}'
}
for c in 1 64; do
  requests=$(( c == 1 ? 100 : 1280 ))
  read -r s0 n0 r0 < <(scrape)
  report=$("$bin/evaluator" load --endpoint "$url" --data-dir "$data" --split "$split" \
    --concurrency "$c" --requests "$requests" --json)
  read -r s1 n1 r1 < <(scrape)
  echo "$report" | python3 -c "
import json, sys
r = json.load(sys.stdin)
steps, rows, secs = $n1 - $n0, $r1 - $r0, $s1 - $s0
r['server_mean_batch'] = rows / steps
r['server_step_ms'] = 1e3 * secs / steps
r['p99_target_ms'] = 2 * r['server_step_ms'] * r['mean_steps']
print(json.dumps(r))"
done
