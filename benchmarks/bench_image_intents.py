"""Where the image intents' variation comes from: the shared offset, windows, slots, steps, and
the camera (benchmarks/results/health.md, "Why the image codebook collapsed").

    python benchmarks/bench_image_intents.py --checkpoint demo --data DATA [--windows 64]

Prints, for the goal-masked prior's raw image intents z (B, H, P, D) on held-out windows: the
share of E|z|^2 in the mean intent, the mean cosine of random pairs raw and centred, the shares of
the centred energy in the per-window, per-slot and per-step means, and how far uniform grey
frames move z and the encoder memory.
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--windows", type=int, default=64)
    ap.add_argument("--split", default="all", choices=("val", "all"))
    args = ap.parse_args(argv)

    from hydra_server.diagnostics.checkpoint_health import load_health_data
    from hydra_server.model.checkpoint import load_checkpoint
    from hydra_server.model.loading import checkpoint_path

    model = load_checkpoint(checkpoint_path(args.checkpoint)).eval()
    c = model.config
    dataset, _ = load_health_data(model, args.data, split=args.split, max_frames=1)
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(dataset), generator=g)[:args.windows]
    with torch.no_grad():
        b = dataset.batch(idx)
        B = len(idx)
        grey = model.encode_images(torch.full((1, c.context_length, 3, c.image_size, c.image_size), 0.5))
        out = {}
        for name, lat in (("real", b["hist_latents"]), ("grey", grey.expand(B, -1, -1, -1, -1))):
            ctx = model.encode_history(lat, b["hist_poses"], b["hist_actions"])  # (B, H*P, d)
            tokens = model.decode_intents(ctx, model.intent_queries(batch_size=B, horizon=c.horizon)).tokens
            out[name] = (ctx, model.image_projection(tokens))  # z (B, H, P, D)
        ctx, z = out["real"]
        flat = z.reshape(-1, z.shape[-1])  # (B*H*P, D)
        mu = flat.mean(0)
        zc = z - mu
        energy = float(zc.pow(2).sum(-1).mean())

        def pair_cos(v):
            u = F.normalize(v, dim=-1)
            i = torch.randperm(len(u), generator=g)[:4000]
            j = torch.randperm(len(u), generator=g)[:4000]
            return float((u[i] * u[j]).sum(-1).mean())

        report = {
            "windows": B,
            "mean_share": float(mu.pow(2).sum() / flat.pow(2).sum(-1).mean()),
            "pair_cosine_raw": pair_cos(flat), "pair_cosine_centred": pair_cos(flat - mu),
            "centred_share_per_window": float(zc.mean(dim=(1, 2)).pow(2).sum(-1).mean()) / energy,
            "centred_share_per_slot": float(zc.mean(dim=(0, 1)).pow(2).sum(-1).mean()) / energy,
            "centred_share_per_step": float(zc.mean(dim=(0, 2)).pow(2).sum(-1).mean()) / energy,
            "grey_intent_change": float((z - out["grey"][1]).pow(2).sum(-1).mean()) / energy,
            "grey_memory_change": float((ctx - out["grey"][0]).pow(2).mean() / ctx.var(correction=0)),
        }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
