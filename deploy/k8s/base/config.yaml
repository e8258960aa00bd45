apiVersion: v1
kind: ConfigMap
metadata:
  name: envdrop-config
data:
  # Training iterations of the run the learner takes (and takes back after a restart).
  ITERS: "2000"
  # The run's folder on the learner's volume.
  RUN: "synth"
  # Seconds before a silent actor's work order goes to another actor.
  ACTOR_TIMEOUT: "30"
  LEARNER_THREADS: "2"
  ACTOR_THREADS: "1"
---
# Checkpoints the speaker service and the Navigator serve: copied here from the learner's
# volume (`runs/<run>/best`, `runs/speaker/best`), mounted read-only by many pods.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: envdrop-checkpoints
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 5Gi}
