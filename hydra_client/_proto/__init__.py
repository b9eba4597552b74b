"""Generated from proto/hydra/v1/hydra.proto by scripts/gen_proto.py; do not edit."""
