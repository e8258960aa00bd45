apiVersion: v1
kind: Service
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: learner
spec:
  # Headless: actors resolve `learner` to the one learner pod.
  clusterIP: None
  selector:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: learner
  ports:
    - name: rollout
      port: 50051
      targetPort: rollout
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: envdrop
    app.kubernetes.io/component: learner
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: envdrop
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: envdrop
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 120
      initContainers:
        # The built-in synthetic world, written the same in every pod (it is seeded).
        - name: world
          image: envdrop:latest
          imagePullPolicy: IfNotPresent
          command: ["r2r", "synth", "--out", "/world/synth"]
          volumeMounts:
            - {name: world, mountPath: /world}
      containers:
        - name: learner
          image: envdrop:latest
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef: {name: envdrop-config}
          command:
            - learner
            - --data-dir=/world/synth
            - --out=/data/runs/$(RUN)
            - --iters=$(ITERS)
            - --threads=$(LEARNER_THREADS)
            - --actor-timeout=$(ACTOR_TIMEOUT)
            - --transport=grpc
            - --listen=0.0.0.0:50051
            - --metrics-addr=0.0.0.0:9100
            # Takes the run back from the volume after a restart; starts it the first time.
            - --resume-or-start
            - --tls-cert=/etc/envdrop/tls/server.pem
            - --tls-key=/etc/envdrop/tls/server.key
            - --tls-client-ca=/etc/envdrop/tls/ca.pem
            - --auth-token-file=/etc/envdrop/token/token
          ports:
            - {name: rollout, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          startupProbe:
            exec:
              command:
                - learner
                - health
                - --endpoint=grpcs://127.0.0.1:50051
                - --tls-domain=learner
                - --tls-ca=/etc/envdrop/tls/ca.pem
                - --tls-cert=/etc/envdrop/tls/client.pem
                - --tls-key=/etc/envdrop/tls/client.key
            periodSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec:
              command:
                - learner
                - health
                - --endpoint=grpcs://127.0.0.1:50051
                - --tls-domain=learner
                - --tls-ca=/etc/envdrop/tls/ca.pem
                - --tls-cert=/etc/envdrop/tls/client.pem
                - --tls-key=/etc/envdrop/tls/client.key
            periodSeconds: 10
          livenessProbe:
            exec:
              command:
                - learner
                - health
                - --endpoint=grpcs://127.0.0.1:50051
                - --tls-domain=learner
                - --tls-ca=/etc/envdrop/tls/ca.pem
                - --tls-cert=/etc/envdrop/tls/client.pem
                - --tls-key=/etc/envdrop/tls/client.key
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 8Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: runs, mountPath: /data/runs}
            - {name: world, mountPath: /world, readOnly: true}
            - {name: tls, mountPath: /etc/envdrop/tls, readOnly: true}
            - {name: token, mountPath: /etc/envdrop/token, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - {name: world, emptyDir: {}}
        - {name: tmp, emptyDir: {}}
        - name: tls
          secret: {secretName: envdrop-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: envdrop-token, defaultMode: 0440}
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 10Gi}
