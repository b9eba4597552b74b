"""Per-component forward times of the Hydra model on CPU (or CUDA), one observation.

    python benchmarks/bench_model.py [--presets tiny small] [--candidates 18] [--repeats 10] [--json FILE]

Components are the calls a Discrete Latent Planning request makes, in order: VAE encode of the K
history frames, the history encoder (once), one batched decoder pass for B candidates (shared
memory), deterministic decode of B candidates, the flow heads on the winner (pose/action 10 NFE,
visual 50 NFE over H frames), and the VAE decode of H frames; plus one training step
(forward + backward) for scale. Weights are random: times do not depend on them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from hydra_server.model import HydraModel, get_preset
from hydra_server.training.objective import compute_losses


def _time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def bench(preset: str, candidates: int, repeats: int, device: str) -> dict[str, float]:
    c = get_preset(preset)
    torch.manual_seed(0)
    model = HydraModel(c).to(device).eval()
    K, H, S = c.context_length, c.horizon, c.image_size
    imgs = torch.rand(1, K, 3, S, S, device=device)
    poses, acts = torch.zeros(1, K, 3, device=device), torch.zeros(1, K, 2, device=device)
    out: dict[str, float] = {}
    with torch.inference_mode():
        lat = model.encode_images(imgs)
        out["vae_encode_K_frames"] = _time(lambda: model.encode_images(imgs), repeats)
        out["encode_history"] = _time(lambda: model.encode_history(lat, poses, acts), repeats)
        ctx = model.encode_history(lat, poses, acts)
        kv = model.memory_kv(ctx)
        q = model.intent_queries(batch_size=candidates, horizon=H)
        out[f"decode_intents_B{candidates}"] = _time(lambda: model.decode_intents(kv, q), repeats)
        it = model.decode_intents(kv, q)
        out[f"deterministic_decode_B{candidates}"] = _time(
            lambda: model.decode_deterministic(it.pose.quantized, it.action.quantized), repeats)
        win_p, win_a, win_i = it.pose.quantized[:1], it.action.quantized[:1], it.image.quantized[:1]
        out[f"flow_pose_{c.nfe_pose}nfe"] = _time(lambda: model.flow_decode_pose(win_p), repeats)
        out[f"flow_action_{c.nfe_action}nfe"] = _time(lambda: model.flow_decode_action(win_a), repeats)
        out[f"flow_visual_{c.nfe_visual}nfe_H{H}"] = _time(lambda: model.flow_decode_image(win_i),
                                                           max(1, repeats // 3))
        fut = model.flow_decode_image(win_i, nfe=1)
        out[f"vae_decode_H{H}_frames"] = _time(lambda: model.decode_latents(fut), repeats)
    # One training step at a modest batch (forward + backward), for scale.
    model.train()
    B = min(8, c.batch_size)
    batch = {
        "hist_latents": torch.randn(B, K, c.latent_channels, c.latent_size, c.latent_size, device=device),
        "hist_poses": torch.zeros(B, K, 3, device=device), "hist_actions": torch.rand(B, K, 2, device=device),
        "fut_latents": torch.randn(B, H, c.latent_channels, c.latent_size, c.latent_size, device=device),
        "fut_poses": torch.cumsum(torch.rand(B, H, 3, device=device) * 0.1, 1),
        "fut_actions": torch.rand(B, H, 2, device=device), "target_horizon": H,
    }

    def step():
        model.zero_grad(set_to_none=True)
        compute_losses(model, batch)["loss"].backward()

    out[f"train_step_B{B}_H{H}"] = _time(step, max(1, repeats // 3), warmup=1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--candidates", type=int, default=18)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--json", help="also write the numbers to this file")
    args = ap.parse_args(argv)
    results = {}
    print(f"device={args.device} torch={torch.__version__} threads={torch.get_num_threads()}")
    for p in args.presets:
        results[p] = bench(p, args.candidates, args.repeats, args.device)
        print(f"\n{p}: median ms")
        for k, v in results[p].items():
            print(f"  {k:<32}{v:>10.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
