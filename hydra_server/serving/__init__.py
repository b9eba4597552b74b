"""gRPC serving of the Hydra model (hydra.v1): wire conversion (``wire``), request options ->
planners (``planners``), the model worker (``worker``), metrics (``metrics``), the servicer
(``service``), the server (``server``) and the ``hydra-server`` command (``cli``).

    from hydra_server.serving import create_server
    server, port = await create_server(model, port=0)

Attributes are imported lazily, so ``hydra-server --help`` (and its errors) need no torch import.
"""

__all__ = ["HydraServer", "create_server", "WireError"]


def __getattr__(name):
    if name in ("HydraServer", "create_server"):
        from . import server
        return getattr(server, name)
    if name == "WireError":
        from .wire import WireError
        return WireError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
