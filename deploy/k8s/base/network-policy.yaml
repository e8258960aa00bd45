# Only actors reach the learner's Rollout port; anyone in the namespace may scrape metrics.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner-rollout
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: learner
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: envdrop
              app.kubernetes.io/component: actor
      ports:
        - {protocol: TCP, port: 50051}
    - ports:
        - {protocol: TCP, port: 9100}
---
# The speaker service is for actors; the Navigator for any client.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: speaker-from-actors
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: speaker
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: envdrop
              app.kubernetes.io/component: actor
      ports:
        - {protocol: TCP, port: 50052}
    - ports:
        - {protocol: TCP, port: 9100}
