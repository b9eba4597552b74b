"""The robot's side of the recording format: what ``client.drive(..., record="run.mcap")`` writes
(:mod:`.session_recorder`), and the bounded queue and writer thread the server's ``--record``
writes through too (:mod:`.bounded_writer`).

Here, not beside the server's writer (:mod:`hydra_server.serving.recording`), because the robot
install must write recordings without torch or foxglove-sdk: this package needs the standard
library and, for MCAP, only the ``[record]`` extra. The server imports from here, never the
reverse.
"""
from .bounded_writer import BoundedWriter
from .session_recorder import CHANNELS, EXTRA, SessionRecorder, record_path

__all__ = ["CHANNELS", "EXTRA", "BoundedWriter", "SessionRecorder", "record_path"]
