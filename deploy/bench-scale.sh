#!/usr/bin/env bash
# How training scales with actor containers on this machine:
#   bash deploy/bench-scale.sh [ACTOR COUNTS...]      (default: 1 2 4)
# For each count N: the learner (1 libtorch thread) and N actor containers (1 thread each)
# on a private network train IL+RL on the default synthetic world for ITERS iterations
# (default 12), synchronous (or with MAX_LAG=K, asynchronous with that lag bound: in
# synchronous IL+RL an iteration has two orders, so at most two actors work at once). Prints one JSON line per N: the actors' episode-steps
# per second while orders flow (first to last submission), the record and snapshot bytes
# each actor moves per second, the learner's intake time per record. Everything made is
# labelled and removed at the end. Run it on an idle machine.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
counts=("$@")
[ ${#counts[@]} -gt 0 ] || counts=(1 2 4)
iters="${ITERS:-12}"
lag=()
[ -n "${MAX_LAG:-}" ] && lag=(--max-lag "$MAX_LAG")
id="$$-$(date +%s)"
label="org.envdrop.bench=scale-$id"
image="envdrop-scale:$id"
net="envdrop-scale-$id"
vol="envdrop-scale-$id"
cleanup() {
  docker ps -aq --filter "label=$label" | xargs -r docker rm -f >/dev/null 2>&1 || true
  docker network ls -q --filter "label=$label" | xargs -r docker network rm >/dev/null 2>&1 || true
  docker volume ls -q --filter "label=$label" | xargs -r docker volume rm >/dev/null 2>&1 || true
  docker image rm -f "$image" >/dev/null 2>&1 || true
}
trap cleanup EXIT
bash "$root/deploy/build-image.sh" --tag "$image" >&2
docker network create --label "$label" "$net" >/dev/null
docker volume create --label "$label" "$vol" >/dev/null
docker run --rm --label "$label" --network none -v "$vol:/data" "$image" r2r synth --out /data/world >/dev/null
for n in "${counts[@]}"; do
  docker run -d --label "$label" --name "learner-$id" --network "$net" --network-alias learner \
    -v "$vol:/data" "$image" learner --data-dir /data/world --iters "$iters" --threads 1 \
    --eval-every 100000 --eval-splits val_seen --transport grpc --listen 0.0.0.0:50051 --insecure \
    --out "/data/scale-$n" --force "${lag[@]}" >/dev/null
  for k in $(seq 1 "$n"); do
    docker run -d --label "$label" --name "actor$k-$id" --network "$net" -e RUST_LOG=info,transport::worker=debug \
      -v "$vol:/data:ro" "$image" actor --learner grpc://learner:50051 --data-dir /data/world --threads 1 >/dev/null
  done
  code=$(timeout 1800 docker wait "learner-$id")
  [ "$code" = 0 ] || { docker logs --tail 20 "learner-$id" >&2; exit 1; }
  # Actors see the run end within a second or two.
  for k in $(seq 1 "$n"); do timeout 60 docker wait "actor$k-$id" >/dev/null || true; done
  {
    echo "=== learner"
    docker logs "learner-$id" 2>&1
    for k in $(seq 1 "$n"); do echo "=== actor"; docker logs "actor$k-$id" 2>&1; done
  } | python3 -c '
import re, sys, json, datetime
n, iters, lag = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
who, submits, steps, summary = None, [], 0, {}
for line in sys.stdin:
    if line.startswith("=== "):
        who = line[4:].strip(); continue
    m = re.match(r"(\S+Z) ", line)
    t = datetime.datetime.fromisoformat(m.group(1).replace("Z", "+00:00")).timestamp() if m else None
    if who == "actor" and "submitted" in line and t:
        submits.append(t)
    if who == "actor" and "actor stopping" in line:
        steps += int(re.search(r"episode_steps=(\d+)", line).group(1))
    if who == "learner" and "distributed rollouts" in line:
        summary = dict(re.findall(r"(\w+)=([0-9.]+)", line))
span = max(submits) - min(submits)
per_actor = span * n
print(json.dumps({
    "actors": n, "iterations": iters, "max_lag": lag or None, "episode_steps": steps, "seconds": round(span, 2),
    "episode_steps_per_s": round(steps / span, 1),
    "record_bytes_per_s_per_actor": round(float(summary["record_bytes"]) / per_actor),
    "snapshot_bytes": int(summary["snapshot_bytes"]),
    "snapshot_bytes_per_s_per_actor_at_most": round(int(summary["snapshot_bytes"]) * iters / span),
    "intake_us_per_record": float(summary["intake_us_per_record"]),
    "records": int(summary["applied"]),
}))
' "$n" "$iters" "${MAX_LAG:-}"
  docker ps -aq --filter "label=$label" --filter "name=(learner|actor)" | xargs -r docker rm -f >/dev/null
done
