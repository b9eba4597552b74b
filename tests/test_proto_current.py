import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None, reason="grpcio-tools not installed")
def test_generated_code_is_current(tmp_path):
    spec = importlib.util.spec_from_file_location("gen_proto", ROOT / "scripts" / "gen_proto.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    for fresh in gen.generate(tmp_path):
        checked_in = ROOT / "hydra_client" / "_proto" / fresh.name
        assert checked_in.read_text() == fresh.read_text(), (
            f"{checked_in} is stale: run `python scripts/gen_proto.py` after editing proto/hydra/v1/hydra.proto")


def test_generated_code_imports_without_grpc_tools():
    from hydra_client._proto import hydra_pb2, hydra_pb2_grpc

    assert hydra_pb2.DESCRIPTOR.package == "hydra.v1"
    assert hasattr(hydra_pb2_grpc, "HydraPlannerStub")
