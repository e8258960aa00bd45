# A cluster: 16 actors of 2 threads, a learner of 8 threads, the image from your registry.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: envdrop
resources:
  - ../../base
replicas:
  - {name: actor, count: 16}
images:
  - name: envdrop
    newName: registry.example.invalid/envdrop
    newTag: "0.1.0"
configMapGenerator:
  - name: envdrop-config
    behavior: merge
    literals: ["LEARNER_THREADS=8", "ACTOR_THREADS=2"]
patches:
  - target: {kind: StatefulSet, name: learner}
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/resources/requests/cpu
        value: "8"
