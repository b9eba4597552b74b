"""gRPC serving of the Hydra model (hydra.v1): wire conversion (``wire``), request options ->
planners (``planners``), the model worker (``worker``), metrics (``metrics``), the server's
options (``config``), the servicer (``service``), the server (``server``) and the
``hydra-server`` command (``cli``).

    from hydra_server.serving import HydraServer, ServerConfig
    server = HydraServer(model, ServerConfig(port=0))

Attributes are imported lazily, so ``hydra-server --help`` (and its errors) need no torch import.
"""

__all__ = ["HydraServer", "ServerConfig", "create_server", "WireError"]


def __getattr__(name):
    if name in ("HydraServer", "create_server"):
        from . import server
        return getattr(server, name)
    if name == "ServerConfig":
        from .config import ServerConfig
        return ServerConfig
    if name == "WireError":
        from .wire import WireError
        return WireError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
