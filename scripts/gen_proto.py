"""Regenerate the checked-in protobuf/gRPC code from proto/hydra/v1/hydra.proto.

    python scripts/gen_proto.py [--out DIR]

Output goes to hydra_client/_proto/ (the robot client installs it without grpcio-tools). The
generated gRPC module imports its messages with a relative import, so the package needs no
top-level ``hydra`` module on sys.path.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROTO_DIR = ROOT / "proto"
PROTO = PROTO_DIR / "hydra" / "v1" / "hydra.proto"
DEFAULT_OUT = ROOT / "hydra_client" / "_proto"


def generate(out: pathlib.Path) -> list[pathlib.Path]:
    from grpc_tools import protoc  # dev-only dependency

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "_gen"
    tmp.mkdir(exist_ok=True)
    rc = protoc.main(["grpc_tools.protoc", f"-I{PROTO_DIR}", f"--python_out={tmp}", f"--pyi_out={tmp}",
                      f"--grpc_python_out={tmp}", str(PROTO)])
    if rc != 0:
        raise SystemExit(f"protoc failed with exit code {rc}")
    written = []
    for name in ("hydra_pb2.py", "hydra_pb2.pyi", "hydra_pb2_grpc.py"):
        src = tmp / "hydra" / "v1" / name
        text = src.read_text()
        text = re.sub(r"^from hydra\.v1 import hydra_pb2 as", "from . import hydra_pb2 as", text, flags=re.M)
        dst = out / name
        dst.write_text(text)
        written.append(dst)
    for p in sorted(tmp.rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    tmp.rmdir()
    init = out / "__init__.py"
    if not init.exists():
        init.write_text('"""Generated from proto/hydra/v1/hydra.proto by scripts/gen_proto.py; do not edit."""\n')
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    for p in generate(args.out):
        print(p.relative_to(ROOT) if p.is_relative_to(ROOT) else p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
