# Prometheus for deploy/compose: scrapes air2's GET /metrics (container port
# 9090 on the compose network) every 5 s.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: air2
    scrape_interval: 5s
    metrics_path: /metrics
    static_configs:
      - targets: ["air2:9090"]
        labels:
          service: air2
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
