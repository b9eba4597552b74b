"""The ``hydra-bench`` harness (the command is :mod:`.cli`, its run :mod:`.bench`), split by what each part measures:

- :mod:`.flops`: the analytic matmul-FLOP count of one DLP plan from the model's shapes, a
  ``FlopCounterMode`` cross-check that also counts the CPU attention kernel, and the measured
  matrix-multiply throughput that turns FLOPs into a roofline time.
- :mod:`.call_timing`: per-call timing (and FLOP counting) of the model methods a planner calls, from
  outside the planner, and the DLP stage breakdown built from those calls.
- :mod:`.serving`: a loopback gRPC server in a background thread, the Plan-over-gRPC overhead, R
  concurrent robots, and the robot-side cost of building a request.
- :mod:`.workloads`: the paper's search budget, a synthetic history and the planners (through
  :mod:`hydra_server.planning.registry`, as the server builds them).
- :mod:`.capacity`: the capacity model (``hydra-bench --capacity``), predicted plans/s and p95
  against the number of robots for a device; :mod:`.cli_common`: what the commands share.

Every timing goes through :mod:`hydra_server.timing` (the device barrier and percentile).
"""
