# Prometheus scrape configuration for deploy/compose.yaml (profile `monitoring`): every
# envdrop process serves its metrics at :9100/metrics.
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: learner
    static_configs: [{targets: ["learner:9100"]}]
  - job_name: speaker-service
    static_configs: [{targets: ["speaker-service:9100"]}]
  - job_name: navigator
    static_configs: [{targets: ["navigator:9100"]}]
