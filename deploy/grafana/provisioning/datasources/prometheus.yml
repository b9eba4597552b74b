# The dashboard refers to this datasource by uid, so the uid must stay "prometheus".
apiVersion: 1

datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # The hydra-server scrape interval (deploy/prometheus/prometheus.yml): $__rate_interval is
      # derived from it, so rate() windows always span several scrapes.
      timeInterval: 5s
