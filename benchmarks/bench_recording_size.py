"""What ``hydra-server --record`` writes per plan of a Drive-like stream: bytes on disk per plan and
per channel.

    python benchmarks/bench_recording_size.py --checkpoint demo --plans 20 [--json OUT]
    python benchmarks/bench_recording_size.py --synthetic 224 --context 8 --plans 20

A real server records ``--plans`` Plan calls over a sliding window of one stream of noise frames
(plan i sees frames i..i+K-1, as consecutive Drive plans at 4 Hz do); the file is read back with
the ``mcap`` reader. ``--synthetic S`` skips the model: the recorder's own writer
(``recorder.write_mcap``) writes records of that window at S px with K = ``--context``, so the
paper's 224 px can be sized on a CPU. Noise frames are PNG's worst case (a camera's compress
better). It runs on any checkout that records plan inputs (the numbers before frames were stored
once per file come from running it on such a checkout).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np


def _stream(n: int, size: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def _served(directory: str, checkpoint: str, plans: int) -> tuple[int, int]:
    """(image size, K) of ``checkpoint``; its server records ``plans`` sliding-window plans."""
    from hydra_client import HydraClient, observation
    from hydra_server.model.loading import load_model
    from hydra_server.serving.worker import run_in_fresh_thread
    from hydra_server.testing.server_thread import ServerThread

    loaded = run_in_fresh_thread(load_model, checkpoint, "cpu")
    cfg = loaded.model.config
    k, frames = cfg.context_length, _stream(plans + cfg.context_length - 1, cfg.image_size)
    t0 = time.monotonic() - 0.25 * len(frames)
    stream = [observation(t0 + 0.25 * j, f, (0.25 * j, 0.0, 0.0), (1.0, 0.0)) for j, f in enumerate(frames)]
    srv = ServerThread(loaded.model, record_dir=directory, trained=loaded.trained)
    client = HydraClient(srv.address, timeout=120.0, robot_id="size")
    try:
        for i in range(plans):
            client.plan(stream[i:i + k], goal_xy=(2.0, 0.5), seed=i + 1)
    finally:
        client.close()
        srv.stop(grace=5.0)
    return cfg.image_size, k


def _synthetic(directory: str, size: int, k: int, plans: int) -> None:
    from hydra_server.serving.recording.plan_input import PlanInput
    from hydra_server.serving.recording.recorder import PlanRecord, write_mcap

    frames = [np.ascontiguousarray(f.transpose(2, 0, 1)) for f in _stream(plans + k - 1, size)]
    records = []
    for i in range(plans):
        w = range(i, i + k)
        inputs = PlanInput(rpc="Drive", request_id=str(i), planner="dlp", options={}, constraints=None, seed=0,
                           generator_state=bytes(5056), budget_ms=None, precision="fp32", image_size=size,
                           context_length=k, horizon=8, stamps=[0.25 * j for j in w],
                           images=[frames[j].copy() for j in w], poses=[np.array([0.25 * j, 0.0, 0.0]) for j in w],
                           actions=[np.array([1.0, 0.0]) for _ in w], goal_position=np.array([2.0, 0.5]))
        records.append(PlanRecord(
            log_time_ns=1_000_000_000 + i, rpc="Drive", request_id=str(i), robot_id="size", planner="dlp",
            image=frames[i + k - 1].copy(), history_poses=np.zeros((k, 3)), newest_pose=np.zeros(3),
            goal_points=np.array([[2.0, 0.5]]), poses=np.zeros((8, 3)), actions=np.zeros((8, 2)),
            candidate_poses=np.zeros((32, 8, 3)), candidate_costs=np.arange(32.0), inputs=inputs))
    write_mcap(Path(directory) / "hydra-synthetic-0.mcap", records)


def main(argv=None) -> int:
    from mcap.reader import make_reader

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--synthetic", type=int, metavar="S", help="no model: records at S px written directly")
    ap.add_argument("--context", type=int, default=8, help="--synthetic: K (default 8)")
    ap.add_argument("--plans", type=int, default=20)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        write_s = None
        if args.synthetic:
            size, k = args.synthetic, args.context
            t0 = time.perf_counter()
            _synthetic(d, size, k, args.plans)
            write_s = time.perf_counter() - t0  # the recorder thread's work: encoding and writing
        else:
            size, k = _served(d, args.checkpoint, args.plans)
        files = sorted(Path(d).glob("hydra-*.mcap"))
        on_disk = sum(f.stat().st_size for f in files)
        per_topic, count = Counter(), Counter()
        for f in files:
            with open(f, "rb") as fh:
                for _, ch, msg in make_reader(fh).iter_messages():
                    per_topic[ch.topic] += len(msg.data)
                    count[ch.topic] += 1
    plans = count["/hydra/plan_input"]
    out = {"source": f"synthetic {size} px" if args.synthetic else args.checkpoint, "image_size": size,
           "context_length": k, "plans": plans, "files": len(files), "bytes_on_disk": on_disk,
           "bytes_per_plan": on_disk / plans, "messages": dict(count),
           "message_bytes_per_plan": {t: b / plans for t, b in sorted(per_topic.items())},
           "write_ms_per_plan": None if write_s is None else write_s / plans * 1e3}
    print(f"{out['source']}: {plans} plans, S = {size}, K = {k}: {on_disk / plans / 1e3:.1f} kB per plan on disk "
          f"({on_disk} bytes in {len(files)} file(s))"
          + ("" if write_s is None else f"; written in {write_s / plans * 1e3:.1f} ms per plan"))
    for t, b in out["message_bytes_per_plan"].items():
        print(f"  {t}: {count[t]} messages, {b / 1e3:.1f} kB per plan")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
