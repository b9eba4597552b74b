"""One image preprocessing: wire decoding, the GNM frame loader and the simulator camera give
the model the same pixels for the same frame."""

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("torch")

from hydra_client._proto import hydra_pb2 as pb  # noqa: E402
from hydra_server.model.images import MAX_ASPECT, centre_crop, to_model_size, within_aspect  # noqa: E402
from hydra_server.serving.wire import decode_image  # noqa: E402
from hydra_server.training.gnm import load_image  # noqa: E402


def _frame(h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _wire(rgb, size):
    msg = pb.Image(raw=pb.RawImage(height=rgb.shape[0], width=rgb.shape[1], rgb=rgb.tobytes()))
    return decode_image(msg, size, "image").permute(1, 2, 0).numpy()


def _gnm(rgb, size, tmp_path):
    path = tmp_path / "frame.png"  # lossless: the file holds exactly these pixels
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return load_image(path, size)


@pytest.mark.parametrize("h, w", [(128, 128), (96, 128), (128, 96), (64, 64), (37, 41)])
def test_wire_and_training_frames_agree_pixel_for_pixel(tmp_path, h, w):
    rgb = _frame(h, w)
    expected = to_model_size(rgb, 64)
    assert expected.shape == (64, 64, 3)
    np.testing.assert_array_equal(_wire(rgb, 64), expected)
    np.testing.assert_array_equal(_gnm(rgb, 64, tmp_path), expected)


def test_training_crops_what_serving_refuses(tmp_path):
    wide = _frame(60, 120)
    assert not within_aspect(120, 60) and within_aspect(80, 60)
    np.testing.assert_array_equal(_gnm(wide, 32, tmp_path), to_model_size(centre_crop(wide), 32))
    assert centre_crop(wide).shape[1] == round(60 * MAX_ASPECT)
    with pytest.raises(ValueError, match="aspect ratio beyond 4:3"):
        _wire(wide, 32)


def test_sim_camera_downsamples_like_the_model_input():
    pytest.importorskip("pybullet")
    from hydra_sim.scene import generate_scenario
    from hydra_sim.world import SimWorld

    sc = generate_scenario("obstructed", 3)
    with SimWorld(sc, image_size=128, supersample=1) as full, SimWorld(sc, image_size=64, supersample=2) as cam:
        x, y, yaw = 0.3, -0.2, 0.4
        np.testing.assert_array_equal(cam.render_at(x, y, yaw), to_model_size(full.render_at(x, y, yaw), 64))
