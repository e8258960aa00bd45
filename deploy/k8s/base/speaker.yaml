apiVersion: v1
kind: Service
metadata:
  name: speaker
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: speaker
spec:
  selector:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: speaker
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: speaker
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: speaker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: speaker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: envdrop
        app.kubernetes.io/component: speaker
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
        - name: speaker
          image: envdrop:latest
          imagePullPolicy: IfNotPresent
          command:
            - speaker-service
            - --checkpoint=/data/runs/speaker/best
            - --data-dir=/world/synth
            - --listen=0.0.0.0:50052
            - --metrics-addr=0.0.0.0:9100
            - --tls-cert=/etc/envdrop/tls/server.pem
            - --tls-key=/etc/envdrop/tls/server.key
            - --auth-token-file=/etc/envdrop/token/token
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9100}
          startupProbe:
            exec:
              command: [speaker-service, health, --endpoint=grpcs://127.0.0.1:50052, --tls-domain=speaker, --tls-ca=/etc/envdrop/tls/ca.pem]
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: [speaker-service, health, --endpoint=grpcs://127.0.0.1:50052, --tls-domain=speaker, --tls-ca=/etc/envdrop/tls/ca.pem]
            periodSeconds: 10
          livenessProbe:
            exec:
              command: [speaker-service, health, --endpoint=grpcs://127.0.0.1:50052, --tls-domain=speaker, --tls-ca=/etc/envdrop/tls/ca.pem]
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
