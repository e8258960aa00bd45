# Voluntary disruptions (node drains) leave at least one actor and one server of each
# service; the learner is one pod that resumes from its volume, so a drain may move it.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: actor
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: actor
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: speaker
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: speaker
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: navigator
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: navigator
