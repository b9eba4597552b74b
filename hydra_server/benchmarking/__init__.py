"""The ``hydra-bench`` harness (the command is :mod:`.cli`, its run :mod:`.bench`), split by what each part measures:

- :mod:`.flops`: the analytic matmul-FLOP count of one DLP plan from the model's shapes, a
  ``FlopCounterMode`` cross-check that also counts the CPU attention kernel, and the measured
  matrix-multiply throughput that turns FLOPs into a roofline time.
- :mod:`.probe`: per-call timing (and FLOP counting) of the model methods a planner calls, from
  outside the planner, and the DLP stage breakdown built from those calls.
- :mod:`.serving`: a loopback gRPC server in a background thread, the Plan-over-gRPC overhead, R
  concurrent robots, and the robot-side cost of building a request.
- :mod:`.workloads`: the paper's search budget, a synthetic history and the planners (through
  :mod:`hydra_server.planning.registry`, as the server builds them).
- :mod:`.timing`: the device barrier and percentile every benchmark times with.
- :mod:`.recording` and :mod:`.replay`: ``hydra-replay``, a ``--record`` file's plans read back
  and planned again with another checkpoint or planner setting, and where they diverge.
- :mod:`.faultproxy`: link faults (stall, drop, delay, refuse, reorder) between a client and a
  real server on loopback, for the link-fault tests and ``benchmarks/link_faults.py``.
"""
