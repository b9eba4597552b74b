apiVersion: 1

providers:
  - name: hydra
    orgId: 1
    folder: Hydra
    type: file
    # The JSON in deploy/grafana/dashboards is the source of truth: edits made in the UI would be
    # lost on the next reload, so they are refused.
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      # compose.yml mounts deploy/grafana/dashboards here.
      path: /var/lib/grafana/dashboards
