"""Every cap a file reader applies before it allocates, at its boundary: a file at the limit is
read, one byte (or one unit) over it is refused with the reader's error naming the file and the
limit. Checkpoints: MAX_HEADER_BYTES, the module counts, MAX_DERIVED_BYTES. GNM folders:
MAX_PKL_BYTES, MAX_ACTIONS_BYTES, MAX_PERTURBED_BYTES, a .npy header's declared size. Bags:
MAX_METADATA_BYTES (tests/test_bags.py), MAX_FRAME_PIXELS."""

import json
import pickle
import struct
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from hydra_server.model import checkpoint as ckpt_mod
from hydra_server.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
)
from hydra_server.training import gnm
from hydra_server.training.gnm import GNMError, load_trajectory


# --- checkpoints -----------------------------------------------------------------------------------------
@pytest.fixture
def ckpt(tiny_model, tmp_path):
    return save_checkpoint(tiny_model, tmp_path / "m.safetensors", {"note": "x"})


def _with_header(src, dst, edit=None, pad_to=None):
    data = src.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    if edit:
        edit(header)
    text = json.dumps(header).encode()
    if pad_to is not None:
        text += b" " * (pad_to - len(text))  # safetensors pads its header with spaces too
    dst.write_bytes(struct.pack("<Q", len(text)) + text + data[8 + n:])
    return dst


def test_header_length_at_the_limit_is_read_over_it_refused(ckpt, tmp_path):
    limit = ckpt_mod.MAX_HEADER_BYTES
    at = _with_header(ckpt, tmp_path / "at.safetensors", pad_to=limit)
    assert read_checkpoint_metadata(at)["note"] == "x"
    over = _with_header(ckpt, tmp_path / "over.safetensors", pad_to=limit + 1)
    with pytest.raises(CheckpointError, match=rf"over.safetensors.*header length {limit + 1} bytes, over the "
                                              rf"{limit}-byte limit"):
        read_checkpoint_metadata(over)
    # a length past the end of the file is named as such, before anything is read
    short = tmp_path / "short.safetensors"
    short.write_bytes(struct.pack("<Q", 1000) + b"{}")
    with pytest.raises(CheckpointError, match="short.safetensors' is truncated or corrupt: header length 1000 bytes, "
                                              "the file holds 2"):
        read_checkpoint_metadata(short)


def _set_config(header, **fields):
    meta = header["__metadata__"]
    config = json.loads(meta["model_config"])
    config.update(fields)
    meta["model_config"] = json.dumps(config)


def test_a_module_count_over_the_files_tensor_count_is_refused_before_building(ckpt, tmp_path):
    n = len(json.loads(ckpt.read_bytes()[8:8 + struct.unpack("<Q", ckpt.read_bytes()[:8])[0]])) - 1
    at = _with_header(ckpt, tmp_path / "at.safetensors", lambda h: _set_config(h, encoder_layers=n))
    with pytest.raises(CheckpointError, match="does not fit the model"):  # built (on meta), then compared
        load_checkpoint(at)
    over = _with_header(ckpt, tmp_path / "over.safetensors", lambda h: _set_config(h, decoder_layers=n + 1))
    with pytest.raises(CheckpointError, match=rf"decoder_layers={n + 1} modules, the file holds {n} tensors"):
        load_checkpoint(over)
    huge = _with_header(ckpt, tmp_path / "huge.safetensors", lambda h: _set_config(h, d_model=2**20, ff_dim=2**30))
    with pytest.raises(CheckpointError, match="does not fit the model"):  # no memory taken for the weights
        load_checkpoint(huge)


def test_memory_beyond_the_files_tensors_is_capped(ckpt, monkeypatch):
    import torch

    from hydra_server.model.hydra import HydraModel

    model = load_checkpoint(ckpt)
    with torch.device("meta"):
        probe = HydraModel(model.config)
    derived = sum(t.numel() * t.element_size() for t in (*probe.parameters(), *probe.buffers())) - sum(
        v.numel() * v.element_size() for v in probe.state_dict().values())
    assert derived > 0
    monkeypatch.setattr(ckpt_mod, "MAX_DERIVED_BYTES", derived)
    load_checkpoint(ckpt)
    monkeypatch.setattr(ckpt_mod, "MAX_DERIVED_BYTES", derived - 1)
    with pytest.raises(CheckpointError, match=rf"model_config needs {derived} bytes beyond the file's tensors"):
        load_checkpoint(ckpt)


def test_deep_and_wrong_typed_configs_are_checkpoint_errors(ckpt, tmp_path):
    cases = {
        "deep": lambda h: h["__metadata__"].update(model_config="[" * 100_000 + "]" * 100_000),
        "deep-vae": lambda h: h["__metadata__"].update(vae_config="{\"a\":" * 50_000 + "1" + "}" * 50_000),
        "inf-width": lambda h: _set_config(h, vae={**json.loads(h["__metadata__"]["vae_config"]),
                                                   "block_out_channels": [8, float("inf")]}),
        "zero-groups": lambda h: _set_config(h, vae={**json.loads(h["__metadata__"]["vae_config"]),
                                                     "norm_num_groups": 0}),
        "long-source": lambda h: h["__metadata__"].update(vae_source="A" * 100_000),
    }
    for name, edit in cases.items():
        bad = _with_header(ckpt, tmp_path / f"{name}.safetensors", edit)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(bad)
        assert f"{name}.safetensors" in str(err.value) and len(str(err.value)) < 2000, (name, str(err.value)[:300])


# --- GNM folders ----------------------------------------------------------------------------------------------
def _trajectory(tmp_path, n=25):
    folder = tmp_path / "traj"
    folder.mkdir(exist_ok=True)
    for t in range(n):
        (folder / f"{t}.jpg").write_bytes(b"")
    return folder


def _padded(data: bytes, size: int) -> bytes:
    assert len(data) <= size
    return data + b"\0" * (size - len(data))  # readers stop at the pickle's STOP / the array's end


def test_pickle_size_at_the_limit_is_read_over_it_refused(tmp_path):
    folder = _trajectory(tmp_path)
    body = pickle.dumps({"position": np.zeros((25, 2)), "yaw": np.zeros(25)}, protocol=4)
    limit = 4096
    (folder / "traj_data.pkl").write_bytes(_padded(body, limit))
    assert len(load_trajectory(folder, max_pkl_bytes=limit)) == 25
    (folder / "traj_data.pkl").write_bytes(_padded(body, limit + 1))
    with pytest.raises(GNMError, match=rf"traj_data.pkl: traj_data.pkl is {limit + 1} bytes, over the {limit}-byte"):
        load_trajectory(folder, max_pkl_bytes=limit)


@pytest.mark.parametrize("name, limit_name, array", [
    ("actions.npy", "MAX_ACTIONS_BYTES", np.zeros((25, 2))),
    ("perturbed.npy", "MAX_PERTURBED_BYTES", np.zeros(25, bool)),
])
def test_npy_size_at_the_limit_is_read_over_it_refused(tmp_path, monkeypatch, name, limit_name, array):
    import io

    folder = _trajectory(tmp_path)
    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((25, 2)), "yaw": np.zeros(25)}))
    buf = io.BytesIO()
    np.save(buf, array)
    limit = 4096
    monkeypatch.setattr(gnm, limit_name, limit)
    (folder / name).write_bytes(_padded(buf.getvalue(), limit))
    load_trajectory(folder)
    (folder / name).write_bytes(_padded(buf.getvalue(), limit + 1))
    with pytest.raises(GNMError, match=rf"{name}: {name} is {limit + 1} bytes, over the {limit}-byte limit"):
        load_trajectory(folder)


def test_a_npy_header_cannot_declare_more_than_its_file_holds(tmp_path):
    folder = _trajectory(tmp_path)
    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((25, 2)), "yaw": np.zeros(25)}))
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000, 2), }"
    text = header.encode() + b" " * (-(len(header) + 11) % 64) + b"\n"
    (folder / "actions.npy").write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text + b"\0" * 400)
    with pytest.raises(GNMError, match=r"actions.npy: field 'actions': shape \(1000000000000, 2\) of float64 needs "
                                       r"16000000000000 bytes, the file holds 400"):
        load_trajectory(folder)
    # an exact fit is read (and then checked as actions)
    (folder / "actions.npy").write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text + b"\0" * 0)
    with pytest.raises(GNMError, match="needs 16000000000000 bytes, the file holds 0"):
        load_trajectory(folder)


def test_npy_headers_numpy_cannot_parse_are_gnm_errors(tmp_path):
    folder = _trajectory(tmp_path)
    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((25, 2)), "yaw": np.zeros(25)}))
    for header in ("[" * 5000, "{'descr': '<f8', 'fortran_order': False, 'shape': (25, 2), 'x': __import__('os')}"):
        text = header.encode() + b"\n"
        (folder / "perturbed.npy").write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text)
        with pytest.raises(GNMError, match="perturbed.npy: not a readable .npy array without pickle"):
            load_trajectory(folder)


def test_a_folder_or_dangling_link_in_a_files_place_is_a_gnm_error(tmp_path):
    folder = _trajectory(tmp_path)
    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((25, 2)), "yaw": np.zeros(25)}))
    (folder / "actions.npy").mkdir()
    with pytest.raises(GNMError, match="actions.npy: cannot read actions.npy"):
        load_trajectory(folder)
    (folder / "actions.npy").rmdir()
    (folder / "7.jpg").unlink()
    (folder / "7.jpg").symlink_to("/nonexistent/7.jpg")
    with pytest.raises(GNMError, match=r"7.jpg: frame missing \(1 of the 25"):
        load_trajectory(folder)


def test_a_pickle_declaring_a_million_frames_costs_no_million_paths(tmp_path):
    from fuzz_files import peak_rss_mib

    folder = _trajectory(tmp_path, 3)
    n = 600_000  # 14.4 MB of float64 poses: under MAX_PKL_BYTES
    (folder / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((n, 2)), "yaw": np.zeros(n)}))
    before = peak_rss_mib()
    with pytest.raises(GNMError, match=rf"3.jpg: frame missing \({n - 3} of the {n} frames"):
        load_trajectory(folder)
    assert peak_rss_mib() - before < 120


def test_a_frame_declaring_more_pixels_than_the_limit_is_refused_undecoded(tmp_path):
    from hydra_server.model.images import MAX_FRAME_PIXELS
    from hydra_server.training.gnm import load_image

    good = tmp_path / "0.jpg"
    assert cv2.imwrite(str(good), np.full((24, 32, 3), 90, np.uint8))
    assert load_image(good, 16).shape == (16, 16, 3)
    jpeg = bytearray(good.read_bytes())
    sof = next(i for i in range(2, len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xC0)
    jpeg[sof + 5:sof + 9] = struct.pack(">HH", 40000, 40000)
    (tmp_path / "1.jpg").write_bytes(bytes(jpeg))
    with pytest.raises(GNMError, match=rf"1.jpg: frame size 40000x40000 is empty or over the {MAX_FRAME_PIXELS}"):
        load_image(tmp_path / "1.jpg", 16)
    # decoded as cv2.imread decodes it
    ref = cv2.cvtColor(cv2.resize(cv2.imread(str(good)), (16, 16), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(load_image(good, 16), ref)


# --- bags ------------------------------------------------------------------------------------------------------
def test_frame_pixels_at_the_limit_pass_over_it_are_refused():
    pytest.importorskip("rosbags")
    from hydra_server.training.bags import (
        MAX_FRAME_PIXELS,
        BagError,
        _check_pixels,
        _decode,
    )

    side = int(MAX_FRAME_PIXELS ** 0.5)
    _check_pixels(side, side, "bag")
    with pytest.raises(BagError, match=rf"bag: image size {side}x{side + 1} is empty or over the"):
        _check_pixels(side, side + 1, "bag")
    # a JPEG whose header declares 65535 x 65535 in a few hundred bytes: refused unread
    jpeg = bytearray(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    sof = next(i for i in range(2, len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xC0)
    jpeg[sof + 5:sof + 9] = struct.pack(">HH", 65535, 65535)
    msg = SimpleNamespace(data=np.frombuffer(bytes(jpeg), np.uint8), format="jpeg")
    with pytest.raises(BagError, match="bag m0: image size 65535x65535 is empty or over the"):
        _decode(msg, "sensor_msgs/msg/CompressedImage", "bag m0")
    raw = SimpleNamespace(encoding="rgb8", height=0, width=16, step=48, data=np.zeros(0, np.uint8))
    with pytest.raises(BagError, match="bag m1: image size 16x0 is empty"):
        _decode(raw, "sensor_msgs/msg/Image", "bag m1")
