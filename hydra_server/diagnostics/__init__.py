"""What a checkpoint has learned, checked: the health report and its release gates
(:mod:`.checkpoint_health`), the latent probe (:mod:`.latent_probe`: does the VAE latent hold
where the obstacles are), the obstacle probes on the simulator (:mod:`.obstacle_probes`) and
``hydra-model-info`` (:mod:`.cli`), which prints a preset's parameter counts or a checkpoint's
health.

A layer of its own above ``model``, ``planning`` and ``training``: the checks run planners, the
training objective and the simulator, which ``model`` may not import; ``hydra_sim`` stays free of
torch, so its probes live here. Only ``benchmarking`` may import this layer.
"""
