# One small node: one actor, one of each server, a short run.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: envdrop-dev
resources:
  - ../../base
replicas:
  - {name: actor, count: 1}
  - {name: speaker, count: 1}
  - {name: navigator, count: 1}
configMapGenerator:
  - name: envdrop-config
    behavior: merge
    literals: ["ITERS=200"]
