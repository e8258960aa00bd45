apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: actor
spec:
  # Scale is this one number (or `kubectl scale deployment/actor --replicas=N`).
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: envdrop
        app.kubernetes.io/component: actor
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      initContainers:
        - name: world
          image: envdrop:latest
          imagePullPolicy: IfNotPresent
          command: ["r2r", "synth", "--out", "/world/synth"]
          volumeMounts:
            - {name: world, mountPath: /world}
      containers:
        - name: actor
          image: envdrop:latest
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef: {name: envdrop-config}
          command:
            - actor
            # The learner by its Service name; an actor whose learner restarts rebuilds
            # its connection and registers again by itself, with backoff.
            - --learner=grpcs://learner:50051
            - --data-dir=/world/synth
            - --threads=$(ACTOR_THREADS)
            - --tls-ca=/etc/envdrop/tls/ca.pem
            - --tls-cert=/etc/envdrop/tls/client.pem
            - --tls-key=/etc/envdrop/tls/client.key
            - --auth-token-file=/etc/envdrop/token/token
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: world, mountPath: /world, readOnly: true}
            - {name: tls, mountPath: /etc/envdrop/tls, readOnly: true}
            - {name: token, mountPath: /etc/envdrop/token, readOnly: true}
      volumes:
        - {name: world, emptyDir: {}}
        - name: tls
          secret: {secretName: envdrop-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: envdrop-token, defaultMode: 0440}
