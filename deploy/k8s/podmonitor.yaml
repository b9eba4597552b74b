# For prometheus-operator (kube-prometheus-stack). Your Prometheus' podMonitorSelector may need
# a matching label, e.g. release: <helm release name>.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: hydra-server
  labels:
    app.kubernetes.io/name: hydra-server
spec:
  # job="hydra-server", as the alerts and the dashboard expect (up{job="hydra-server"}); without
  # it the operator names the job <namespace>/hydra-server and HydraServerDown never matches.
  jobLabel: app.kubernetes.io/name
  selector:
    matchLabels:
      app.kubernetes.io/name: hydra-server
  podMetricsEndpoints:
    - port: metrics
      path: /metrics
      interval: 5s
      scrapeTimeout: 4s
