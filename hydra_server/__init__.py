"""hydra-nav workstation side: the Hydra model, planners and the gRPC server.

Kept free of imports so that ``import hydra_server.model.config`` stays cheap (no torch).
"""
