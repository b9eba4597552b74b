"""The ``hydra-bench`` harness (the command is :mod:`.cli`, its run :mod:`.bench`), split by what each
part measures: :mod:`.flops` (a DLP plan's matmul FLOPs and the device's matmul rate),
:mod:`.call_timing` (the model calls a planner makes, and DLP's stages), :mod:`.serving` (loopback
gRPC, R concurrent robots, the robot's cost of a request), :mod:`.workloads` (the paper's search
budget, a synthetic history, the planners as the server builds them), :mod:`.capacity` (predicted
plans per second and p95 against robots for a device) and :mod:`.cli_common` (what the commands
share). Every timing goes through :mod:`hydra_server.timing` (the device barrier and percentile).
Details: docs/benchmarking.md.
"""
