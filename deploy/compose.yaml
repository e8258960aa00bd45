# envdrop on one machine with Compose: `docker-compose -f deploy/compose.yaml up --scale actor=3`
# (or `docker compose ...`). Needs the image from `bash deploy/build-image.sh`.
#
# world    writes the built-in synthetic world into the `world` volume, once;
# learner  trains IL+RL on it, taking rollouts from the actors over gRPC; runs and
#          checkpoints in the `runs` volume (restart it with ENVDROP_RESUME=--resume to
#          take the run back); Prometheus metrics on :9100;
# actor    rollout actors, found by the learner's name on the private network; scale
#          with --scale actor=N;
# profile `serve`: speaker-service and navigator (evaluator serve) on checkpoints in `runs`;
# profile `monitoring`: Prometheus scraping them (needs a prom/prometheus image loaded
#          locally: there is no registry here).
#
# Everything here is on one private network and listens with --insecure (no TLS, no
# token). deploy/compose.tls.yaml turns on TLS and the token: see deploy/README.md.
x-envdrop: &envdrop
  image: ${ENVDROP_IMAGE:-envdrop:latest}
  labels:
    org.envdrop.deploy: compose
  networks: [envdrop]
  init: true

services:
  world:
    <<: *envdrop
    command: ["r2r", "synth", "--out", "/world/synth"]
    volumes: ["world:/world"]

  learner:
    <<: *envdrop
    depends_on:
      world:
        condition: service_completed_successfully
    command:
      - learner
      - --data-dir=/world/synth
      - --out=/data/runs/${ENVDROP_RUN:-compose}
      - --iters=${ENVDROP_ITERS:-2000}
      - --threads=${ENVDROP_LEARNER_THREADS:-2}
      - --transport=grpc
      - --listen=0.0.0.0:50051
      - --insecure
      - --actor-timeout=30
      - --metrics-addr=0.0.0.0:9100
      - ${ENVDROP_RESUME:---force}
    volumes: ["world:/world:ro", "runs:/data/runs"]
    ports: ["127.0.0.1:9100:9100"]
    stop_grace_period: 60s
    healthcheck:
      test: ["CMD", "learner", "health", "--endpoint", "grpc://127.0.0.1:50051"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s

  actor:
    <<: *envdrop
    depends_on:
      world:
        condition: service_completed_successfully
    command:
      - actor
      - --learner=grpc://learner:50051
      - --data-dir=/world/synth
      - --threads=${ENVDROP_ACTOR_THREADS:-1}
    volumes: ["world:/world:ro"]
    deploy:
      replicas: 2

  speaker-service:
    <<: *envdrop
    profiles: [serve]
    command:
      - speaker-service
      - --checkpoint=/data/runs/${ENVDROP_SPEAKER_RUN:-speaker}/best
      - --data-dir=/world/synth
      - --listen=0.0.0.0:50052
      - --insecure
      - --metrics-addr=0.0.0.0:9100
    volumes: ["world:/world:ro", "runs:/data/runs:ro"]
    healthcheck:
      test: ["CMD", "speaker-service", "health", "--endpoint", "grpc://127.0.0.1:50052"]
      interval: 10s
      timeout: 5s
      retries: 3

  navigator:
    <<: *envdrop
    profiles: [serve]
    command:
      - evaluator
      - serve
      - --checkpoint=/data/runs/${ENVDROP_RUN:-compose}/best
      - --data-dir=/world/synth
      - --listen=0.0.0.0:50053
      - --insecure
      - --metrics-addr=0.0.0.0:9100
    volumes: ["world:/world:ro", "runs:/data/runs:ro"]
    ports: ["127.0.0.1:50053:50053"]
    healthcheck:
      test: ["CMD", "evaluator", "health", "--endpoint", "grpc://127.0.0.1:50053"]
      interval: 10s
      timeout: 5s
      retries: 3

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:latest}
    profiles: [monitoring]
    labels:
      org.envdrop.deploy: compose
    networks: [envdrop]
    volumes: ["./prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:9090:9090"]

networks:
  envdrop:
    labels:
      org.envdrop.deploy: compose

volumes:
  world:
    labels:
      org.envdrop.deploy: compose
  runs:
    labels:
      org.envdrop.deploy: compose
