"""The server's side of the recording format: the ``--record`` writer (:mod:`.recorder`), a plan's
input as recorded (:mod:`.plan_input`), a recording read back (:mod:`.reader`) and
``hydra-replay`` (:mod:`.replay`), which plans it again.

Inside ``serving`` because the format is the server's plan path written down: the pipeline hands
every answered plan to the writer, plan inputs are validated by ``wire``'s rules, and replay
rebuilds the planner and history as the pipeline does, so a package above serving would import
serving and be imported by it. The robot's writer and the queue both writers share live in
:mod:`hydra_client.recording` (no torch, no foxglove-sdk on the robot).
"""
