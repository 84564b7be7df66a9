# Prometheus scraping a CrossMaps deployment, every service:
# - the query service's /metrics on its API (query latency and answers by memory and status,
#   upstream errors, text cache, liveliness of the mapper and the encoders, map cells and update
#   age, fusion latency, refused payloads). It requires its bearer token on /metrics: give
#   Prometheus a copy of /etc/crossmaps/query.token, readable by the prometheus user only.
# - the mapper (frames fused, the join, commits, cells, drops by reason), each encoder (frames
#   and tiles encoded, batch fill and queue wait, texts, drops by reason) and each rover's bridge
#   (frames sent and acknowledged, the source's counts) on their `--metrics` ports
#   (CROSSMAPS_*_METRICS in deploy/hosts/*.env). Every process also reports its memory, CPU time
#   and start time (process_*) and `crossmaps_service_info{service, instance_id}`.
# The Zenoh router counts nothing of ours and has no metrics endpoint.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: crossmaps-query
    metrics_path: /metrics
    scheme: http
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/crossmaps-query.token
    static_configs:
      - targets: ["map-host.lan:8000"]
        labels:
          deployment: crossmaps
  - job_name: crossmaps-mapper
    static_configs:
      - targets: ["map-host.lan:9101"]
        labels:
          deployment: crossmaps
  - job_name: crossmaps-encoder
    static_configs:
      # one target per encoder (GPU box and port)
      - targets: ["gpu-box.lan:9102"]
        labels:
          deployment: crossmaps
  - job_name: crossmaps-bridge
    static_configs:
      # one target per rover
      - targets: ["rover0.lan:9103", "rover1.lan:9103"]
        labels:
          deployment: crossmaps
