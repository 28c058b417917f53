# air2 with Prometheus and Grafana, for trying the service and its dashboard
# on one machine (Docker cannot run on the project's machines: this file is
# checked by scripts/check-deploy.sh but has not been run there).
#
#   docker compose -f deploy/compose/docker-compose.yml up --build
#   docker compose -f deploy/compose/docker-compose.yml --profile load up   # + a load generator
#
# gRPC on localhost:50051, air2's metrics on localhost:9091/metrics,
# Prometheus on localhost:9090, Grafana on localhost:3000 (anonymous viewer;
# dashboard "air2").
name: air2

services:
  air2:
    build:
      context: ../..
      dockerfile: Dockerfile
      target: runtime
    image: air2:0.1.0
    # The image's CMD: serve --config /etc/air2/air2.toml (deploy/air2.toml).
    environment:
      # ONNX Runtime threads per session: match the CPU limit below.
      AIR2__MODELS__INTRA_THREADS: "2"
      AIR2__SERVER__RASTER_WORKERS: "2"
    ports:
      - "50051:50051"
      - "9091:9090"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    # Longer than server.drain_timeout_s (20 s).
    stop_grace_period: 30s
    cpus: 2
    mem_limit: 1g
    # The image's HEALTHCHECK (air2 health) decides "healthy".
    restart: unless-stopped

  # Optional: steady load from the scenarios in the image, so the dashboard
  # shows something. `--profile load` starts it.
  loadgen:
    # The image the air2 service builds.
    image: air2:0.1.0
    pull_policy: never
    profiles: ["load"]
    depends_on:
      air2:
        condition: service_healthy
    entrypoint: ["air2"]
    command:
      - loadtest
      - --addr
      - air2:50051
      - --scenarios
      - /usr/local/share/air2/fixtures/intersections.tfrecord
      - --rate
      - "20"
      - --duration
      - "3600"
    read_only: true
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    healthcheck:
      disable: true

  prometheus:
    image: prom/prometheus:v3.13.2
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - air2
    restart: unless-stopped

  grafana:
    image: grafana/grafana:12.4.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:-admin}"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/air2.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
