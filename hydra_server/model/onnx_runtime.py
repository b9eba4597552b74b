"""ONNX export of the encoder, decoder and deterministic heads, and an ONNX Runtime path for them.

``hydra-export-onnx --checkpoint FILE|demo|preset:NAME --out DIR`` writes the three graphs and a
manifest; :func:`use_onnxruntime` swaps a loaded model's encoder, decoder and deterministic heads
for ONNX Runtime sessions, so every planner runs on it unchanged (the VAE, the quantisation and
the flow heads stay torch). On a CPU it was slower than torch for the same plans
(benchmarks/results/runtime_options.md), so it stays an option (``hydra-server --runtime
onnxruntime``), torch the default. Files, dynamic axes and parity: docs/model.md §5.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["OnnxModelError", "build_parser", "cli", "export_onnx", "main", "use_onnxruntime"]

_FILES = ("encoder.onnx", "decoder.onnx", "heads.onnx")
_MAX_BATCH = 4096  # the export's symbolic batch bound (requests are limited far below it)


class OnnxModelError(ValueError):
    """ONNX files that do not belong to the model, or a failed export; the message says which."""


class _Encoder(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, latents, poses, actions, image_valid, pose_valid, action_valid):
        return self.m.encode_history(latents, poses, actions, image_valid, pose_valid, action_valid)


class _Decoder(torch.nn.Module):
    """decode_intents up to (not including) quantisation: ctx (1, H*P, d), queries (B, h, d) ->
    tokens (B, h, P, d)."""

    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, ctx, queries):
        m, c = self.m, self.m.config
        P, d = c.tokens_per_frame, c.d_model
        B, h, _ = queries.shape
        kv = m.memory_kv(ctx)
        pos = m.tokenizer.positional_encoding(torch.arange(1, h + 1, device=queries.device))  # (h, P, d)
        x = (queries[:, :, None, :] + pos).reshape(B, h * P, d)  # (B, h*P, d)
        return m.decoder(x, kv).reshape(B, h, P, d)  # (B, h, P, d)


class _Heads(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, pose_codes, action_codes):
        return self.m.pose_det(pose_codes), self.m.action_det(action_codes)


def _fingerprint(model) -> str:
    return model.config.to_json()


def export_onnx(model, out_dir: str | os.PathLike[str], opset: int | None = None) -> Path:
    """Export ``model``'s encoder, decoder and deterministic heads to ``out_dir``; returns it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = model.config
    K, H, D, d = c.context_length, c.horizon, c.code_dim, c.d_model
    model = model.eval()
    dev = next(model.parameters()).device
    if dev.type != "cpu":
        raise OnnxModelError(f"export runs on the CPU copy of the model, got one on {dev}")
    batch = torch.export.Dim("batch", min=1, max=_MAX_BATCH)
    cand = torch.export.Dim("candidates", min=1, max=_MAX_BATCH)
    steps = torch.export.Dim("h", min=1, max=H)
    lat = torch.zeros(2, K, c.latent_channels, c.latent_size, c.latent_size)
    ones = torch.ones(2, K, dtype=torch.bool)
    kw: dict[str, Any] = {"dynamo": True, "external_data": False}
    if opset is not None:
        kw["opset_version"] = opset
    with torch.no_grad():
        torch.onnx.export(_Encoder(model), (lat, torch.zeros(2, K, 3), torch.zeros(2, K, 2), ones, ones, ones),
                          str(out / "encoder.onnx"), input_names=["latents", "poses", "actions", "image_valid",
                                                                   "pose_valid", "action_valid"],
                          output_names=["ctx"], dynamic_shapes={
                              "latents": {0: batch}, "poses": {0: batch}, "actions": {0: batch},
                              "image_valid": {0: batch}, "pose_valid": {0: batch}, "action_valid": {0: batch}}, **kw)
        ctx = model.encode_history(lat[:1], torch.zeros(1, K, 3), torch.zeros(1, K, 2))
        torch.onnx.export(_Decoder(model), (ctx, torch.zeros(3, H, d)), str(out / "decoder.onnx"),
                          input_names=["ctx", "queries"], output_names=["tokens"],
                          dynamic_shapes={"ctx": {}, "queries": {0: cand, 1: steps}}, **kw)
        torch.onnx.export(_Heads(model), (torch.zeros(3, H, D), torch.zeros(3, H, D)), str(out / "heads.onnx"),
                          input_names=["pose_codes", "action_codes"], output_names=["pose_deltas", "actions"],
                          dynamic_shapes={"pose_codes": {0: cand, 1: steps}, "action_codes": {0: cand, 1: steps}},
                          **kw)
    (out / "manifest.json").write_text(json.dumps({"format": "hydra-nav-onnx", "files": list(_FILES),
                                                   "model_config": _fingerprint(model)}, indent=1))
    return out


def _session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, threads)
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class _OrtMemory:
    """What memory_kv returns on the ONNX path: the context itself (the decoder graph projects
    it to K/V inside, per call: (H*P x d x 2d) per layer, small beside the B-candidate pass)."""

    def __init__(self, ctx: torch.Tensor):
        self.ctx = ctx


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().float().cpu().numpy()) if t.dtype != torch.bool else \
        np.ascontiguousarray(t.detach().cpu().numpy())


def use_onnxruntime(model, onnx_dir: str | os.PathLike[str] | None = None, threads: int | None = None):
    """Run ``model``'s encoder, decoder and deterministic heads on ONNX Runtime (in place; returns
    the model). ``onnx_dir`` None exports to a temporary folder first. The files must come from a
    model with the same config (manifest check)."""
    from .hydra import Intents

    if next(model.parameters()).device.type != "cpu":
        raise OnnxModelError("the ONNX Runtime path serves on the CPU; load the model with --device cpu")
    if onnx_dir is None:
        onnx_dir = export_onnx(model, tempfile.mkdtemp(prefix="hydra-onnx-"))
    d = Path(onnx_dir)
    try:
        manifest = json.loads((d / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise OnnxModelError(f"{d}: no readable manifest.json ({e}); run hydra-export-onnx") from None
    if manifest.get("model_config") != _fingerprint(model):
        raise OnnxModelError(f"{d}: the ONNX files were exported from a different model config; re-export them")
    missing = [f for f in _FILES if not (d / f).is_file()]
    if missing:
        raise OnnxModelError(f"{d}: missing {', '.join(missing)}")
    n = threads or torch.get_num_threads()
    enc, dec, heads = (_session(d / f, n) for f in _FILES)
    c = model.config
    K = c.context_length

    def encode_history(latents, poses, actions, image_valid=None, pose_valid=None, action_valid=None):
        B = latents.shape[0]
        ones = torch.ones(B, K, dtype=torch.bool)
        feed = {"latents": _np(latents), "poses": _np(poses), "actions": _np(actions),
                "image_valid": _np(ones if image_valid is None else image_valid),
                "pose_valid": _np(ones if pose_valid is None else pose_valid),
                "action_valid": _np(ones if action_valid is None else action_valid)}
        return torch.from_numpy(enc.run(None, feed)[0])

    def memory_kv(ctx):
        return [_OrtMemory(ctx)]

    def decode_intents(ctx, queries, forbidden_pose=None, forbidden_action=None, *, image=True):
        mem = ctx[0].ctx if isinstance(ctx, list) else ctx
        if mem.shape[0] != 1:  # the graph broadcasts one history over the candidates
            raise OnnxModelError(f"ONNX decoder takes one context (1, H*P, d), got {tuple(mem.shape)}")
        tokens = torch.from_numpy(dec.run(None, {"ctx": _np(mem), "queries": _np(queries)})[0])
        return Intents(tokens=tokens, **model.quantize_tokens(tokens, forbidden_pose, forbidden_action, image=image))

    def _heads(pose_codes, action_codes):
        lead = pose_codes.shape[:-1]
        p = pose_codes.reshape(-1, 1, pose_codes.shape[-1])  # (N, 1, D): any leading shape
        a = action_codes.reshape(-1, 1, action_codes.shape[-1])
        deltas, acts = heads.run(None, {"pose_codes": _np(p), "action_codes": _np(a)})
        return torch.from_numpy(deltas).reshape(*lead, 3), torch.from_numpy(acts).reshape(*action_codes.shape[:-1], 2)

    # One graph holds both heads (one export, one session); a call for one feeds zeros to the
    # other, a (N x D x 3) product that costs nothing beside the decoder.
    def pose_det(pose_code_vectors):
        return _heads(pose_code_vectors, torch.zeros_like(pose_code_vectors))[0]

    def action_det(action_code_vectors):
        return _heads(torch.zeros_like(action_code_vectors), action_code_vectors)[1]

    model.encode_history, model.memory_kv, model.decode_intents = encode_history, memory_kv, decode_intents
    model.pose_det, model.action_det = pose_det, action_det
    model.runtime = "onnxruntime"
    return model


def build_parser():
    from hydra_client.command import CommandParser, int_in

    ap = CommandParser(prog="hydra-export-onnx", description="Export a Hydra checkpoint's encoder, "
                       "decoder and deterministic heads to ONNX (dynamic batch).")
    ap.add_argument("--checkpoint", required=True, metavar="FILE|demo|preset:NAME")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--opset", type=int_in(7, 99), default=None, help="ONNX opset (default: the exporter's)")
    return ap


def main(argv: list[str] | None = None) -> int:
    import sys

    ap = build_parser()
    args = ap.parse_args(argv)
    from onnx.defs import onnx_opset_version

    if args.opset is not None and args.opset > onnx_opset_version():
        ap.error(f"argument --opset: this onnx knows opsets up to {onnx_opset_version()}, got {args.opset}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        ap.error(f"argument --out: {args.out} exists and is not a directory")
    from .loading import ModelLoadError, load_model

    try:
        loaded = load_model(args.checkpoint, "cpu")
        out = export_onnx(loaded.model, args.out, args.opset)
    except (ModelLoadError, OnnxModelError) as e:
        print(f"hydra-export-onnx: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {', '.join(_FILES)} and manifest.json to {out}")
    return 0


def cli() -> int:
    """The ``hydra-export-onnx`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    from hydra_client.command import run_command

    return run_command(main, prog="hydra-export-onnx")
