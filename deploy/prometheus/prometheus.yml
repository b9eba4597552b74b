# Prometheus for the compose stack (deploy/docker/compose.yml); on Kubernetes use
# deploy/k8s/podmonitor.yaml (prometheus-operator) or the pod's prometheus.io/* annotations.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

# Relative to this file: compose mounts this folder at /etc/prometheus.
rule_files:
  - alerts.yml

scrape_configs:
  - job_name: hydra-server
    # A plan takes ~0.1-1 s and a queue fills in seconds: 5 s keeps spikes visible. Grafana's
    # datasource timeInterval matches, so $__rate_interval covers at least 4 scrapes.
    scrape_interval: 5s
    scrape_timeout: 4s
    metrics_path: /metrics
    static_configs:
      - targets: ["hydra-server:9100"]

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
