#!/usr/bin/env bash
# Validates the deployment files offline: every Kubernetes overlay rendered by
# `kubectl kustomize` (when kubectl exists; else the base's files one by one) against the
# Kubernetes schemas with `kubernetes-validate --strict` (pinned, in a venv made here), and
# the Compose file with `docker-compose config` (or `docker compose config`).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/target/validate-venv"
version=1.37.0
if [ ! -x "$venv/bin/kubernetes-validate" ] || ! "$venv/bin/kubernetes-validate" --version 2>/dev/null | grep -q "$version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "kubernetes-validate==$version"
fi
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
if command -v kubectl >/dev/null; then
  for overlay in "$root"/deploy/k8s/overlays/*/; do
    name=$(basename "$overlay")
    kubectl kustomize "$overlay" >"$tmp/$name.yaml"
    "$venv/bin/kubernetes-validate" --strict --quiet "$tmp/$name.yaml"
    echo "validate.sh: k8s overlay $name: $(grep -c '^kind:' "$tmp/$name.yaml") resources valid"
  done
else
  echo "validate.sh: no kubectl: validating the base's manifests without kustomize" >&2
  find "$root/deploy/k8s/base" -name '*.yaml' ! -name kustomization.yaml -print0 |
    xargs -0 "$venv/bin/kubernetes-validate" --strict --quiet
fi
if command -v docker-compose >/dev/null; then
  docker-compose -f "$root/deploy/compose.yaml" config -q
elif docker compose version >/dev/null 2>&1; then
  docker compose -f "$root/deploy/compose.yaml" config -q
else
  echo "validate.sh: no docker-compose: compose.yaml not checked" >&2
  [ "${CI:-}" != true ] || exit 1
fi
echo "validate.sh: deploy/compose.yaml valid"
