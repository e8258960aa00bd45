apiVersion: v1
kind: Service
metadata:
  name: navigator
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: navigator
spec:
  selector:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: navigator
  ports:
    - {name: grpc, port: 50053, targetPort: grpc}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: navigator
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: navigator
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: navigator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: envdrop
        app.kubernetes.io/component: navigator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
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
        - name: navigator
          image: envdrop:latest
          imagePullPolicy: IfNotPresent
          command:
            - evaluator
            - serve
            - --checkpoint=/data/runs/synth/best
            - --data-dir=/world/synth
            - --listen=0.0.0.0:50053
            - --metrics-addr=0.0.0.0:9100
            - --tls-cert=/etc/envdrop/tls/server.pem
            - --tls-key=/etc/envdrop/tls/server.key
            - --auth-token-file=/etc/envdrop/token/token
          ports:
            - {name: grpc, containerPort: 50053}
            - {name: metrics, containerPort: 9100}
          startupProbe:
            exec:
              command: [evaluator, health, --endpoint=grpcs://127.0.0.1:50053, --tls-domain=navigator, --tls-ca=/etc/envdrop/tls/ca.pem]
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: [evaluator, health, --endpoint=grpcs://127.0.0.1:50053, --tls-domain=navigator, --tls-ca=/etc/envdrop/tls/ca.pem]
            periodSeconds: 10
          livenessProbe:
            exec:
              command: [evaluator, health, --endpoint=grpcs://127.0.0.1:50053, --tls-domain=navigator, --tls-ca=/etc/envdrop/tls/ca.pem]
            periodSeconds: 20
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: world, mountPath: /world, readOnly: true}
            - {name: runs, mountPath: /data/runs, readOnly: true}
            - {name: tls, mountPath: /etc/envdrop/tls, readOnly: true}
            - {name: token, mountPath: /etc/envdrop/token, readOnly: true}
      volumes:
        - {name: world, emptyDir: {}}
        # Checkpoints: the learner's volume read-only (ReadOnlyMany) or a copy; see deploy/README.md.
        - name: runs
          persistentVolumeClaim: {claimName: envdrop-checkpoints, readOnly: true}
        - name: tls
          secret: {secretName: envdrop-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: envdrop-token, defaultMode: 0440}
