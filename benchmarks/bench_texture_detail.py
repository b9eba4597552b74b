"""How much of the simulator's frames a small latent can hold, under coarser or plainer textures
(benchmarks/results/health.md, "Texture detail against what a 256-value latent can hold").

    python benchmarks/bench_texture_detail.py [--frames 256] [--episodes 40] [--seed 7000] [--json OUT]

Frames: the expert's routes through held-out scenes, exactly as ``hydra-sim record --seed 7000
--families training --episodes 40 --supersample 2`` drives them (the health report's held-out
demonstrations), ``--frames`` poses taken evenly over all of them, each rendered at 64 x 64 and
passed through JPEG at ``--jpeg-quality`` (what the recorder writes; 0 skips it). Every texture
variant renders the same poses in the same scenes: it only rewrites each scene's ``Texture``
values after generation (``dataclasses.replace``), so geometry, colours and texture seeds stay
those of the seed; ``hydra_sim`` itself is unchanged (the "flat" variant also swaps the world's
``texture_image`` for one without the per-texel grain, inside this process only).

Per variant it prints the PSNR (dB, uint8 RGB, MSE pooled over every pixel of every frame, as the
health report's VAE PSNR) of the frames against themselves resized down with area averaging to
the mean colour / 8 x 8 / 16 x 16 / 32 x 32 and back up bicubically, and how much the obstacles
stand out: over frames where an obstacle covers at least ``--min-obstacle-px`` whole pixels
(pybullet's segmentation mask, ``SimWorld.render_labels_at``; edge pixels excluded), the mean
absolute RGB difference (0-255, averaged over channels) between the obstacle's mean colour and
the mean colour of every other pixel ("vs rest") and of the pixels in a 3-pixel ring around it
("vs surround"), the second also on the 8 x 8 thumbnail upsampled back ("vs surround @8x8").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import cv2
import numpy as np

from hydra_server.diagnostics.latent_probe import expert_routes, pick_poses, psnr, render_frames, thumbnail
from hydra_sim.scene import Scenario, Texture
import hydra_sim.world as world_mod
from hydra_sim.world import LABEL_MIXED, LABEL_OBSTACLE

SIZES = (1, 8, 16, 32)  # thumbnail side; 1 = the mean colour


def _scaled(k: float):
    return lambda t: dataclasses.replace(t, scale=round(t.scale * k, 6))


def _no_noise(t: Texture) -> Texture:
    return dataclasses.replace(t, kind="plain") if t.kind == "noise" else t


def _plain(t: Texture) -> Texture:
    return dataclasses.replace(t, kind="plain")


def _low_contrast(t: Texture) -> Texture:
    b = tuple(round((x + y) / 2, 6) for x, y in zip(t.color_a, t.color_b))
    return dataclasses.replace(t, color_b=b)


def _chain(*fs):
    def f(t: Texture) -> Texture:
        for g in fs:
            t = g(t)
        return t
    return f


VARIANTS = {
    "current": lambda t: t,
    "scale x2": _scaled(2.0),
    "scale x4": _scaled(4.0),
    "no noise": _no_noise,
    "low contrast": _low_contrast,
    "scale x2 + no noise + low contrast": _chain(_scaled(2.0), _no_noise, _low_contrast),
    "scale x4 + no noise + low contrast": _chain(_scaled(4.0), _no_noise, _low_contrast),
    "plain": _plain,
    "flat (plain, no grain)": _plain,
}
NO_GRAIN = {"flat (plain, no grain)"}  # also drop texture_image's per-texel grain: colour and lighting only


def _flat_image(tex: Texture, size: int = 64) -> np.ndarray:
    return np.full((size, size, 3), np.round(np.asarray(tex.color_a) * 255), np.uint8)


def retextured(sc: Scenario, f) -> Scenario:
    """``sc`` with ``f`` applied to every Texture (floor, ceiling, walls, obstacles)."""
    def shape(s):
        return dataclasses.replace(s, texture=f(s.texture))
    return dataclasses.replace(sc, floor=f(sc.floor), ceiling=None if sc.ceiling is None else f(sc.ceiling),
                               walls=tuple(shape(s) for s in sc.walls),
                               obstacles=tuple(shape(s) for s in sc.obstacles))


def render_variant(picks, f, jpeg_quality: int, grain: bool = True, supersample: int = 2):
    """(frames (N, 64, 64, 3) uint8, labels (N, 64, 64) int8) of the picked poses, textures via
    ``f``; ``grain=False`` swaps the world's ``texture_image`` for flat colour A for the call."""
    if not grain:
        saved, world_mod.texture_image = world_mod.texture_image, _flat_image
        try:
            return render_variant(picks, f, jpeg_quality, supersample=supersample)
        finally:
            world_mod.texture_image = saved
    return render_frames([(retextured(sc, f), poses) for sc, poses in picks], jpeg_quality, supersample)


def obstacle_contrast(frames, labels, min_px: int):
    """(frames used, vs rest, vs surround, vs surround on the 8 x 8 thumbnail); see module doc."""
    kernel = np.ones((3, 3), np.uint8)
    rest, ring, ring8 = [], [], []
    for img, lab in zip(frames, labels):
        obs = lab == LABEL_OBSTACLE
        if obs.sum() < min_px:
            continue
        solid = lab != LABEL_MIXED
        near = cv2.dilate((lab == LABEL_OBSTACLE).astype(np.uint8) | (lab == LABEL_MIXED).astype(np.uint8),
                          kernel, iterations=3).astype(bool)
        others = solid & ~obs
        around = others & near
        if not around.any():
            continue
        f = img.astype(np.float64)
        t8 = thumbnail(img, 8).astype(np.float64)
        mo = f[obs].mean(0)
        rest.append(np.abs(mo - f[others].mean(0)).mean())
        ring.append(np.abs(mo - f[around].mean(0)).mean())
        ring8.append(np.abs(t8[obs].mean(0) - t8[around].mean(0)).mean())
    if not rest:
        return 0, float("nan"), float("nan"), float("nan")
    return len(rest), float(np.mean(rest)), float(np.mean(ring)), float(np.mean(ring8))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7000, help="base seed of the held-out episodes (>= 7000)")
    ap.add_argument("--family", default="training")
    ap.add_argument("--jpeg-quality", type=int, default=95, help="0: no JPEG round trip")
    ap.add_argument("--supersample", type=int, default=2, help="render at k x 64 and area-average (recorder: 2)")
    ap.add_argument("--min-obstacle-px", type=int, default=40)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    routes = expert_routes(args.episodes, args.seed, args.family)
    picks = pick_poses(routes, args.frames)
    n_poses = sum(len(poses) for _, poses in routes)
    step = max(1, n_poses // args.frames)
    t_routes = time.perf_counter() - t0

    rows = []
    for name in args.variants:
        t1 = time.perf_counter()
        frames, labels = render_variant(picks, VARIANTS[name], args.jpeg_quality, grain=name not in NO_GRAIN,
                                        supersample=args.supersample)
        p = {n: psnr(frames, np.stack([thumbnail(im, n) for im in frames])) for n in SIZES}
        n_obs, c_rest, c_ring, c_ring8 = obstacle_contrast(frames, labels, args.min_obstacle_px)
        rows.append({"variant": name, "psnr_db": {str(n): p[n] for n in SIZES}, "obstacle_frames": n_obs,
                     "obstacle_vs_rest": c_rest, "obstacle_vs_surround": c_ring,
                     "obstacle_vs_surround_8x8": c_ring8, "seconds": time.perf_counter() - t1})

    n_frames = sum(len(poses) for _, poses in picks)
    print(f"{n_frames} frames from {len(routes)} expert routes ({args.family}, seed {args.seed}; "
          f"every {step}th of {n_poses} poses), 64 x 64 (supersample {args.supersample}), "
          f"JPEG q{args.jpeg_quality or '-'}; "
          f"routes {t_routes:.1f} s, rendering {sum(r['seconds'] for r in rows):.1f} s\n")
    print("| textures | mean colour | 8 x 8 | 16 x 16 | 32 x 32 | obstacle vs rest | vs surround "
          "| vs surround @8x8 |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        q = r["psnr_db"]
        print(f"| {r['variant']} | " + " | ".join(f"{q[str(n)]:.1f} dB" for n in SIZES)
              + f" | {r['obstacle_vs_rest']:.1f} | {r['obstacle_vs_surround']:.1f} "
              f"| {r['obstacle_vs_surround_8x8']:.1f} |")
    print(f"\nobstacle columns: mean |RGB difference| (0-255) over the {rows[0]['obstacle_frames']} frames "
          f"with >= {args.min_obstacle_px} obstacle pixels")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "frames": n_frames, "routes": len(routes), "poses": n_poses,
                       "routes_seconds": t_routes, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
