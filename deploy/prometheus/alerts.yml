# Alert rules for hydra-server. Unit tests: deploy/prometheus/alerts_test.yml
# (promtool test rules deploy/prometheus/alerts_test.yml).
groups:
  - name: hydra-server
    rules:
      # Sustained p95 above the configured --latency-budget-ms: robots are executing stale plans.
      - alert: HydraPlanLatencyBudgetBurn
        expr: |
          histogram_quantile(0.95, sum by (job, rpc, le) (rate(hydra_plan_duration_seconds_bucket[5m])))
            > on (job) group_left
          max by (job) (hydra_latency_budget_seconds)
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.rpc }} plan p95 is over the latency budget"
          description: >-
            p95 server plan time for {{ $labels.rpc }} on {{ $labels.job }} is
            {{ $value | humanizeDuration }}, above hydra_latency_budget_seconds, for 5 minutes.
            Check the stage breakdown (hydra_plan_stage_duration_seconds): queue time means too
            few replicas; search time means the planner's iterations or candidates are too high.

      # CANCELLED (the robot closed its stream or reconnected) and DEADLINE_EXCEEDED (the
      # client's own deadline, already covered by HydraPlanLatencyBudgetBurn) are client-driven
      # and normal during reconnects, so they are not counted as server errors here.
      # RESOURCE_EXHAUSTED (queue full) and UNAVAILABLE (draining) do count.
      - alert: HydraErrorRatio
        expr: |
          sum by (job) (rate(hydra_request_duration_seconds_count{code!~"OK|CANCELLED|DEADLINE_EXCEEDED"}[5m]))
            /
          sum by (job) (rate(hydra_request_duration_seconds_count[5m]))
            > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "hydra-server error ratio above 5%"
          description: >-
            {{ $value | humanizePercentage }} of RPCs on {{ $labels.job }} ended with a status
            other than OK, CANCELLED or DEADLINE_EXCEEDED over the last 5 minutes. See the
            "Errors by status code" panel for which codes.

      - alert: HydraServerDown
        expr: up{job="hydra-server"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "hydra-server target {{ $labels.instance }} is down"
          description: >-
            Prometheus could not scrape {{ $labels.instance }} for 1 minute: the process is
            gone, still loading its model, or its metrics port is unreachable.

      # Past ~80% of --max-queue, new plans are about to be rejected with RESOURCE_EXHAUSTED.
      - alert: HydraQueueSaturated
        expr: |
          max by (job, instance) (hydra_queue_depth)
            /
          max by (job, instance) (hydra_queue_capacity)
            > 0.8
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "hydra-server queue on {{ $labels.instance }} is over 80% full"
          description: >-
            The model worker queue on {{ $labels.instance }} has been at
            {{ $value | humanizePercentage }} of its capacity for 2 minutes. Add replicas or
            lower the robots' request rate.

      # Some dropping is by design (a Drive stream plans on the newest observation only); most
      # observations being superseded means plans lag far behind the camera rate.
      - alert: HydraStaleObservations
        expr: |
          sum by (job) (rate(hydra_observations_dropped_total[5m]))
            /
          sum by (job) (rate(hydra_observations_received_total[5m]))
            > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Most Drive observations are dropped as stale"
          description: >-
            {{ $value | humanizePercentage }} of Drive observations on {{ $labels.job }} were
            superseded before they were planned on, for 10 minutes: the server plans much
            slower than robots send observations.

      # The anytime planners return their best plan when the deadline hits; a low completion
      # ratio means plans are routinely cut short and of lower quality than configured.
      - alert: HydraAnytimeCutoffs
        expr: |
          sum by (job, planner) (rate(hydra_plan_iterations_completed_total[10m]))
            /
          sum by (job, planner) (rate(hydra_plan_iterations_requested_total[10m]))
            < 0.9
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.planner }} plans complete under 90% of their iterations"
          description: >-
            Only {{ $value | humanizePercentage }} of requested {{ $labels.planner }} planner
            iterations completed over 10 minutes on {{ $labels.job }}: deadlines cut plans
            short. Lower the requested iterations or give plans a longer deadline.
