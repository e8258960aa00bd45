# envdrop on Kubernetes: the learner (StatefulSet, its runs on a PVC, found by actors
# through the headless Service `learner`), actors (Deployment: scale = replicas), the
# speaker service and the Navigator. TLS and the token come from Secrets the operator
# makes (deploy/README.md): `envdrop-tls` (ca.pem, server.pem, server.key, client.pem,
# client.key) and `envdrop-token` (token).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: envdrop
    includeSelectors: false
resources:
  - config.yaml
  - learner.yaml
  - actor.yaml
  - speaker.yaml
  - navigator.yaml
  - network-policy.yaml
  - disruption.yaml
