"""``hydra-server``: serve a Hydra model over gRPC (hydra.v1.HydraPlanner).

    hydra-server --checkpoint model.safetensors [--device auto] [--host 127.0.0.1] [--port 50051]
    hydra-server --checkpoint preset:small       # random weights: plumbing tests only (untrained)
    hydra-server --checkpoint demo               # the demo checkpoint shipped in the package

    hydra-server --checkpoint demo --host 0.0.0.0 --tls-cert server.pem --tls-key server.key \
                 [--tls-client-ca robots-ca.pem] [--tokens tokens.txt]

A non-loopback --host needs TLS (--tls-cert/--tls-key; --tls-client-ca adds mutual TLS) or
--tokens (per-robot bearer tokens, see .auth), or an explicit --insecure.
--foxglove-port N serves live view (Foxglove WebSocket, no authentication) on 127.0.0.1; another
--foxglove-host needs --insecure.
SIGTERM/SIGINT drain (health NOT_SERVING, calls in flight get ``--grace`` seconds) and exit 0.
Logs go to stderr. Nothing is fetched from the network: a checkpoint is a local file.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
import sys

from hydra_client.command import (CommandParser, finite_float, int_in, port, positive_float, positive_int,
                                  run_command)

from ..model.loading import LoadedModel, ModelLoadError, load_model
from .worker import run_in_fresh_thread

__all__ = ["cli", "main"]

log = logging.getLogger("hydra_server")

MAX_GRACE_S = 3600  # a drain longer than an hour is a typo; inf or nan would break the shutdown itself
# gRPC keeps message sizes in a C int: 2 GiB - 1 bytes.
MAX_MESSAGE_MB = 2047


def _parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="hydra-server", description="Serve a Hydra navigation model over gRPC.")
    ap.add_argument("--checkpoint", required=True, metavar="FILE|preset:NAME|demo",
                    help="a .safetensors checkpoint, preset:NAME (random weights), or demo")
    ap.add_argument("--device", default="auto", help="auto (default), cpu, cuda or cuda:N")
    ap.add_argument("--runtime", default="torch", choices=("torch", "onnxruntime"),
                    help="what runs the encoder, decoder and deterministic heads: torch (default) or "
                         "onnxruntime (CPU; exported at start-up unless --onnx-dir holds hydra-export-onnx output)")
    ap.add_argument("--onnx-dir", default=None, metavar="DIR", help="ONNX files from hydra-export-onnx")
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                    help="model arithmetic: auto (default) = bf16 autocast where the device runs bf16 natively "
                         "(CUDA with bf16, CPUs with AMX/AVX512-BF16), else fp32")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the intent decoder (the search loop's pass; CUDA graphs on a GPU) for the "
                         "default request's shapes during warm-up; other shapes run eager. Off by default: on CPU it "
                         "did not pay (benchmarks/bench_compile.py)")
    ap.add_argument("--no-tune-malloc", action="store_true",
                    help="keep glibc malloc's defaults (by default freed activations stay mapped between plans, "
                         "which saves the page faults of re-touching them; see hydra_server.serving.malloc)")
    ap.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1; 0.0.0.0 for all)")
    ap.add_argument("--port", type=port, default=50051, help="gRPC port (default 50051; 0 = any free port)")
    ap.add_argument("--metrics-port", type=port, default=9100,
                    help="Prometheus /metrics port (default 9100; 0 = off)")
    ap.add_argument("--metrics-host", default=None, help="metrics listen address (default: --host)")
    ap.add_argument("--max-queue", type=positive_int, default=8, help="requests waiting for the model (default 8)")
    ap.add_argument("--batch-max-robots", type=int_in(1, 64), default=1, metavar="N",
                    help="queued DLP plans of up to N robots share each model pass (default 1 = off: "
                         "measure it on your device first, benchmarks/results/fleet.md)")
    ap.add_argument("--batch-window-ms", type=finite_float(0, 1000), default=2.0, metavar="MS",
                    help="how long a batch waits for more robots after the first (default 2)")
    # The default is FrameCacheConfig's (planning imports torch; --help must not).
    ap.add_argument("--frame-cache-frames", type=int_in(0, 4096), default=None, metavar="N",
                    help="latents of each robot's last N frames kept, so a Drive window encodes only its new "
                         "frame (default 16; 0 = off)")
    ap.add_argument("--max-message-mb", type=finite_float(0, MAX_MESSAGE_MB, lo_open=True), default=16,
                    help="largest message in MiB (default 16)")
    ap.add_argument("--latency-budget-ms", type=positive_float, default=1000,
                    help="plans slower than this count as budget violations (default 1000)")
    ap.add_argument("--robot-ids", default="", metavar="ID[,ID...]",
                    help="robot ids allowed as the 'robot' metric label (others: 'other'; default none)")
    ap.add_argument("--grace", type=finite_float(0, MAX_GRACE_S), default=5.0,
                    help="seconds calls in flight get on shutdown (default 5)")
    ap.add_argument("--no-reflection", action="store_true", help="do not serve grpc.reflection")
    sec = ap.add_argument_group("security")
    sec.add_argument("--tls-cert", metavar="PEM", help="server certificate chain (enables TLS)")
    sec.add_argument("--tls-key", metavar="PEM", help="server private key")
    sec.add_argument("--tls-client-ca", metavar="PEM",
                     help="CA that signs robot certificates: mutual TLS, clients without one are refused")
    sec.add_argument("--tokens", metavar="FILE",
                     help="per-robot bearer tokens, one 'ROBOT_ID TOKEN' per line (health checks stay open)")
    sec.add_argument("--insecure", action="store_true",
                     help="allow a non-loopback --host with neither TLS nor tokens (a network you trust)")
    lim = ap.add_argument_group("limits")
    lim.add_argument("--max-streams-per-client", type=positive_int, default=8,
                     help="open Imagine/Drive streams per robot token or client address (default 8)")
    lim.add_argument("--max-streams", type=positive_int, default=64, help="open streams over all clients (default 64)")
    lim.add_argument("--max-observation-hz", type=positive_float, default=20.0,
                     help="Drive observations per second per session (default 20)")
    rec = ap.add_argument_group("recording (Foxglove MCAP)")
    rec.add_argument("--record", default=None, metavar="DIR",
                     help="write every plan (frame, poses, goal, candidates, stats) to MCAP files in DIR")
    rec.add_argument("--record-max-mb", type=positive_float, default=256,
                     help="start a new file past this size in MiB (default 256)")
    rec.add_argument("--record-max-files", type=positive_int, default=8,
                     help="files kept in DIR, the oldest deleted past it (default 8)")
    rec.add_argument("--foxglove-port", type=port, default=None, metavar="N",
                     help="serve the same channels live over Foxglove's WebSocket protocol on port N (0 = any "
                          "free port); works with or without --record. The WebSocket has NO authentication: "
                          "anyone who reaches it sees the camera and plans")
    rec.add_argument("--foxglove-host", default="127.0.0.1",
                     help="live view listen address (default 127.0.0.1); a non-loopback address needs --insecure, "
                          "since neither TLS nor --tokens protects it")
    ap.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return ap


async def _serve(config, loaded: LoadedModel, grace: float) -> None:
    from .server import HydraServer

    server = HydraServer(loaded.model, config)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await server.start()
    log.info("hydra-server ready: %s on %s (%s, %s), port %d", loaded.source, loaded.device,
             "trained" if loaded.trained else "UNTRAINED", server.service.precision, server.port)
    await stop.wait()
    log.info("signal received: draining for up to %.1f s", grace)
    await server.stop(grace=grace)


def _config(args):
    """The flags -> a :class:`~.config.ServerConfig` (security files read, listen policy checked);
    ValueError naming the bad option."""
    from ..planning.frame_cache import FrameCacheConfig
    from .auth import AuthError, check_listen_policy, is_loopback, load_tokens, server_credentials
    from .config import ServerConfig
    from .limits import ServingLimits

    if (args.tls_cert is None) != (args.tls_key is None):
        raise AuthError("--tls-cert and --tls-key go together")
    if args.tls_client_ca is not None and args.tls_cert is None:
        raise AuthError("--tls-client-ca needs --tls-cert/--tls-key (mutual TLS is TLS first)")
    credentials = (server_credentials(args.tls_cert, args.tls_key, args.tls_client_ca)
                   if args.tls_cert is not None else None)
    try:
        tokens = load_tokens(args.tokens) if args.tokens is not None else None
    except AuthError as e:
        raise AuthError(f"--tokens: {e}") from None
    check_listen_policy(args.host, tls=credentials is not None, tokens=tokens is not None, insecure=args.insecure)
    if args.foxglove_port is not None and not is_loopback(args.foxglove_host) and not args.insecure:
        covered = " (--tokens/TLS protect the gRPC port only)" if credentials is not None or tokens is not None else ""
        raise AuthError(f"refusing live view on {args.foxglove_host!r}: the Foxglove WebSocket has no authentication"
                        f"{covered}, so any host that can reach it sees the camera and plans. Use the default "
                        f"loopback --foxglove-host (and an SSH tunnel), or --insecure on a network you trust")
    limits = ServingLimits(max_streams_per_client=args.max_streams_per_client, max_streams=args.max_streams,
                           max_observation_hz=args.max_observation_hz)
    return ServerConfig(host=args.host, port=args.port, max_queue=args.max_queue, max_message_mb=args.max_message_mb,
                        latency_budget_ms=args.latency_budget_ms, reflection=not args.no_reflection,
                        metrics_port=args.metrics_port or None, metrics_host=args.metrics_host,
                        robot_ids=tuple(r for r in args.robot_ids.split(",") if r), credentials=credentials,
                        tokens=tokens, limits=limits, precision=args.precision, compile=args.compile,
                        record_dir=args.record, record_max_mb=args.record_max_mb,
                        record_max_files=args.record_max_files, foxglove_port=args.foxglove_port,
                        foxglove_host=args.foxglove_host, batch_max_robots=args.batch_max_robots,
                        batch_window_ms=args.batch_window_ms,
                        frame_cache=FrameCacheConfig() if args.frame_cache_frames is None else
                        FrameCacheConfig(max_frames=args.frame_cache_frames))


def _check_start(config) -> None:
    """What the server will write to and listen on, usable now (OSError naming the flag)."""
    from .start_checks import check_port_free, check_record_dir

    if config.record_dir is not None:
        check_record_dir("--record", config.record_dir, config.record_max_mb)
    taken: dict[int, str] = {}
    for flag, host, number in (("--port", config.host, config.port),
                               ("--metrics-port", config.metrics_listen_host, config.metrics_port),
                               ("--foxglove-port", config.foxglove_host, config.foxglove_port)):
        if number and number in taken:  # one listener each: the second would fail after the model loaded
            raise ValueError(f"{flag} {number}: the same port as {taken[number]}")
        check_port_free(flag, host, number)
        if number:
            taken[number] = flag


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.compile and args.runtime == "onnxruntime":
        log.error("--compile applies to the torch runtime; --runtime onnxruntime runs exported graphs")
        return 2
    try:  # every server option, file and port, checked before the model loads (which can take a while)
        config = _config(args)
        _check_start(config)
    except (ValueError, OSError) as e:  # AuthError is a ValueError
        log.error("%s", e)
        return 2

    def prepare() -> LoadedModel:
        loaded = load_model(args.checkpoint, "cpu" if args.runtime == "onnxruntime" and args.device == "auto"
                            else args.device)
        if args.runtime == "onnxruntime":
            from ..model.onnx_runtime import use_onnxruntime

            use_onnxruntime(loaded.model, args.onnx_dir)
        return loaded

    if not args.no_tune_malloc:
        from .malloc import tune_malloc

        tune_malloc()  # before the model's first allocation
    try:
        # Loaded on a thread that then exits, so its OpenMP team goes with it and the model
        # worker's is the only one left (see run_in_fresh_thread).
        loaded = run_in_fresh_thread(prepare)
        if args.runtime == "onnxruntime":
            if args.precision == "bf16":
                log.warning("--precision bf16 ignored: ONNX Runtime runs the exported fp32 graphs")
            config = dataclasses.replace(config, precision="fp32")
            log.info("encoder, decoder and heads on ONNX Runtime (%s)", args.onnx_dir or "exported at start-up")
        config = dataclasses.replace(config, trained=loaded.trained, checkpoint_metadata=loaded.metadata,
                                     device=loaded.device)
        asyncio.run(_serve(config, loaded, args.grace))
    except (ModelLoadError, OSError, ValueError) as e:  # ValueError: e.g. --precision bf16 on a GPU without it
        log.error("%s", e)
        return 2
    except KeyboardInterrupt:  # Ctrl-C before the server (and its signal handlers) started
        log.info("interrupted before serving")
        return 130
    return 0


def cli() -> int:
    """The ``hydra-server`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-server")


if __name__ == "__main__":
    sys.exit(cli())
