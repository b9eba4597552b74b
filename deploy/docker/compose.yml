# hydra-server + Prometheus + Grafana on one GPU host:
#   docker compose -f deploy/docker/compose.yml up --build
# gRPC on :50051, metrics on :9100, Prometheus on :9090, Grafana on :3000.
name: hydra

services:
  hydra-server:
    build:
      context: ../..
      dockerfile: deploy/docker/Dockerfile
    image: hydra-server:latest
    # Appended to the image's ENTRYPOINT. Add e.g. "--checkpoint", "/models/hydra.safetensors"
    # (with a volume) to serve a real model, or "--robot-ids", "r1,r2" for per-robot metrics.
    command: ["--grace", "20", "--latency-budget-ms", "1000", "--max-queue", "8"]
    # Longer than --grace: the server needs the grace to drain plus time to stop its worker.
    stop_grace_period: 30s
    ports:
      - "50051:50051"
      - "9100:9100"
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ../prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    depends_on:
      - prometheus
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      # Read-only dashboards without a login; set GF_AUTH_ANONYMOUS_ENABLED=false where the host
      # is reachable by others.
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/hydra-plan-time.json
    volumes:
      - ../grafana/provisioning:/etc/grafana/provisioning:ro
      - ../grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
