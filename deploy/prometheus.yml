# Prometheus scraping a CrossMaps deployment: the query service's /metrics on the map host
# (query latency and answers by memory and status, upstream errors, text cache, liveliness of
# the mapper and the encoders, map cells and update age, fusion latency, refused payloads).
# The query service requires its bearer token on /metrics: give Prometheus a copy of
# /etc/crossmaps/query.token, readable by the prometheus user only.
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
