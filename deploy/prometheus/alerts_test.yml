# promtool test rules deploy/prometheus/alerts_test.yml
# Each alert fires on a synthetic bad case and stays quiet on the matching good case, so an
# expression that can never fire (a label mismatch in a division, a wrong suffix) fails here.
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  - name: server down fires after 1m, not while pending
    interval: 1m
    input_series:
      - series: 'up{job="hydra-server", instance="a:9100"}'
        values: '1 1 0 0 0 0'
      - series: 'up{job="hydra-server", instance="b:9100"}'
        values: '1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 2m
        alertname: HydraServerDown
        exp_alerts: []
      - eval_time: 4m
        alertname: HydraServerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: hydra-server, instance: "a:9100"}
            exp_annotations:
              summary: "hydra-server target a:9100 is down"
              description: "Prometheus could not scrape a:9100 for 1 minute: the process is gone, still loading its model, or its metrics port is unreachable."

  - name: queue saturation per instance
    interval: 1m
    input_series:
      - series: 'hydra_queue_depth{job="hydra-server", instance="a:9100"}'
        values: '7x10'
      - series: 'hydra_queue_capacity{job="hydra-server", instance="a:9100"}'
        values: '8x10'
      - series: 'hydra_queue_depth{job="hydra-server", instance="b:9100"}'
        values: '4x10'
      - series: 'hydra_queue_capacity{job="hydra-server", instance="b:9100"}'
        values: '8x10'
    alert_rule_test:
      - eval_time: 5m
        alertname: HydraQueueSaturated
        exp_alerts:
          - exp_labels: {severity: critical, job: hydra-server, instance: "a:9100"}
            exp_annotations:
              summary: "hydra-server queue on a:9100 is over 80% full"
              description: "The model worker queue on a:9100 has been at 87.5% of its capacity for 2 minutes. Add replicas or lower the robots' request rate."

  - name: error ratio ignores CANCELLED and DEADLINE_EXCEEDED
    interval: 1m
    input_series:
      - series: 'hydra_request_duration_seconds_count{job="hydra-server", instance="a:9100", rpc="Plan", code="OK"}'
        values: '0+100x20'
      - series: 'hydra_request_duration_seconds_count{job="hydra-server", instance="a:9100", rpc="Drive", code="CANCELLED"}'
        values: '0+50x20'
      - series: 'hydra_request_duration_seconds_count{job="hydra-server", instance="a:9100", rpc="Plan", code="DEADLINE_EXCEEDED"}'
        values: '0+50x20'
      - series: 'hydra_request_duration_seconds_count{job="hydra-server", instance="a:9100", rpc="Plan", code="INTERNAL"}'
        values: '0+4x20'
    alert_rule_test:
      # 4 / 204 = 2%: quiet, though 104 / 204 calls were not OK.
      - eval_time: 15m
        alertname: HydraErrorRatio
        exp_alerts: []

  - name: error ratio fires on RESOURCE_EXHAUSTED
    interval: 1m
    input_series:
      - series: 'hydra_request_duration_seconds_count{job="hydra-server", instance="a:9100", rpc="Plan", code="OK"}'
        values: '0+90x20'
      - series: 'hydra_request_duration_seconds_count{job="hydra-server", instance="a:9100", rpc="Plan", code="RESOURCE_EXHAUSTED"}'
        values: '0+10x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: HydraErrorRatio
        exp_alerts:
          - exp_labels: {severity: critical, job: hydra-server}
            exp_annotations:
              summary: "hydra-server error ratio above 5%"
              description: "10% of RPCs on hydra-server ended with a status other than OK, CANCELLED or DEADLINE_EXCEEDED over the last 5 minutes. See the \"Errors by status code\" panel for which codes."

  - name: latency budget burn per rpc
    interval: 1m
    input_series:
      # Plan: 10% of plans under 0.5 s, the rest between 1 and 1.5 s -> p95 about 1.47 s.
      - series: 'hydra_plan_duration_seconds_bucket{job="hydra-server", instance="a:9100", rpc="Plan", planner="dlp", robot="other", le="0.5"}'
        values: '0+10x20'
      - series: 'hydra_plan_duration_seconds_bucket{job="hydra-server", instance="a:9100", rpc="Plan", planner="dlp", robot="other", le="1"}'
        values: '0+10x20'
      - series: 'hydra_plan_duration_seconds_bucket{job="hydra-server", instance="a:9100", rpc="Plan", planner="dlp", robot="other", le="1.5"}'
        values: '0+100x20'
      - series: 'hydra_plan_duration_seconds_bucket{job="hydra-server", instance="a:9100", rpc="Plan", planner="dlp", robot="other", le="+Inf"}'
        values: '0+100x20'
      # Drive: every plan under 0.25 s.
      - series: 'hydra_plan_duration_seconds_bucket{job="hydra-server", instance="a:9100", rpc="Drive", planner="dlp", robot="other", le="0.25"}'
        values: '0+100x20'
      - series: 'hydra_plan_duration_seconds_bucket{job="hydra-server", instance="a:9100", rpc="Drive", planner="dlp", robot="other", le="+Inf"}'
        values: '0+100x20'
      - series: 'hydra_latency_budget_seconds{job="hydra-server", instance="a:9100"}'
        values: '1x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: HydraPlanLatencyBudgetBurn
        exp_alerts: []
      - eval_time: 15m
        alertname: HydraPlanLatencyBudgetBurn
        exp_alerts:
          - exp_labels: {severity: critical, job: hydra-server, rpc: Plan}
            exp_annotations:
              summary: "Plan plan p95 is over the latency budget"
              description: "p95 server plan time for Plan on hydra-server is 1.472s, above hydra_latency_budget_seconds, for 5 minutes. Check the stage breakdown (hydra_plan_stage_duration_seconds): queue time means too few replicas; search time means the planner's iterations or candidates are too high."

  - name: stale observations
    interval: 1m
    input_series:
      - series: 'hydra_observations_received_total{job="hydra-server", instance="a:9100"}'
        values: '0+100x30'
      - series: 'hydra_observations_dropped_total{job="hydra-server", instance="a:9100"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: HydraStaleObservations
        exp_alerts:
          - exp_labels: {severity: warning, job: hydra-server}
            exp_annotations:
              summary: "Most Drive observations are dropped as stale"
              description: "60% of Drive observations on hydra-server were superseded before they were planned on, for 10 minutes: the server plans much slower than robots send observations."

  - name: anytime cut-offs per planner
    interval: 1m
    input_series:
      - series: 'hydra_plan_iterations_requested_total{job="hydra-server", instance="a:9100", planner="cem"}'
        values: '0+100x40'
      - series: 'hydra_plan_iterations_completed_total{job="hydra-server", instance="a:9100", planner="cem"}'
        values: '0+80x40'
      - series: 'hydra_plan_iterations_requested_total{job="hydra-server", instance="a:9100", planner="dlp"}'
        values: '0+100x40'
      - series: 'hydra_plan_iterations_completed_total{job="hydra-server", instance="a:9100", planner="dlp"}'
        values: '0+100x40'
    alert_rule_test:
      - eval_time: 30m
        alertname: HydraAnytimeCutoffs
        exp_alerts:
          - exp_labels: {severity: warning, job: hydra-server, planner: cem}
            exp_annotations:
              summary: "cem plans complete under 90% of their iterations"
              description: "Only 80% of requested cem planner iterations completed over 10 minutes on hydra-server: deadlines cut plans short. Lower the requested iterations or give plans a longer deadline."
