"""hydra-nav robot-side thin client; never imports torch.

A robot talks to a ``hydra-server`` (the GPU workstation holding the Hydra navigation World Action
Model) over gRPC (``hydra.v1``). This package depends only on grpcio, protobuf, numpy and
opencv-python-headless, and never imports torch or hydra_server, directly or indirectly (a test
checks ``sys.modules``), so it installs on a robot's computer. :class:`HydraClient` makes the
calls; :class:`DriveSession` turns the Drive stream into a safe (v, w) at any control rate
(:class:`ChunkBlender` or :class:`PathTracker`, then :class:`Deadman`). Every piece:
docs/client.md §1. Units SI (m, rad, s); stamps on the robot's clock; plans in the robot frame of
the newest observation.
"""
from hydra_client.auth import tls_credentials
from hydra_client.blending import Chunk, ChunkBlender, ensemble
from hydra_client.client import HydraClient
from hydra_client.deadman import Deadman
from hydra_client.drive_options import (
    BlendOptions,
    DriveOptions,
    DriveTarget,
    LinkOptions,
    RecordOptions,
)
from hydra_client.errors import HydraError
from hydra_client.messages import (
    ImaginedFrame,
    ModelInfo,
    Plan,
    decode_image,
    encode_image,
    observation,
    pack_array,
    unpack_array,
)
from hydra_client.metrics import ClientMetrics
from hydra_client.service_config import ServiceConfig
from hydra_client.session import DriveSession, SessionStats
from hydra_client.tracking import PathTracker

__all__ = [
    "HydraClient",
    "HydraError",
    "ServiceConfig",
    "tls_credentials",
    "Plan",
    "ImaginedFrame",
    "ModelInfo",
    "DriveSession",
    "SessionStats",
    "DriveTarget",
    "DriveOptions",
    "LinkOptions",
    "BlendOptions",
    "RecordOptions",
    "ChunkBlender",
    "Chunk",
    "ensemble",
    "PathTracker",
    "Deadman",
    "ClientMetrics",
    "observation",
    "encode_image",
    "decode_image",
    "pack_array",
    "unpack_array",
]
