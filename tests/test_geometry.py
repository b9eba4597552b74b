import math

import torch

from hydra_server.model.geometry import integrate_deltas, poses_to_deltas, to_frame, wrap_angle


def test_deltas_round_trip():
    g = torch.Generator().manual_seed(1)
    deltas = torch.stack([torch.rand(4, 12, generator=g), torch.randn(4, 12, generator=g) * 0.1,
                          torch.randn(4, 12, generator=g) * 0.3], -1)
    poses = integrate_deltas(deltas)
    torch.testing.assert_close(poses_to_deltas(poses), deltas, atol=1e-5, rtol=0)


def test_constant_delta_is_an_arc():
    # A constant body-frame step (0.25 m forward, +pi/8 yaw) 16 times closes two full circles' worth of yaw.
    d = torch.tensor([0.25, 0.0, math.pi / 8]).expand(1, 16, 3)
    p = integrate_deltas(d)
    assert abs(float(wrap_angle(p[0, -1, 2]))) < 1e-5
    torch.testing.assert_close(p[0, -1, :2], torch.zeros(2), atol=1e-5, rtol=0)  # back at the start
    assert float(p[0, 3, 1]) > 0  # left turn: positive y


def test_to_frame_puts_origin_at_zero():
    poses = torch.tensor([[[1.0, 2.0, 0.5], [2.0, 2.0, 1.0]]])
    local = to_frame(poses, poses[:, 0])
    torch.testing.assert_close(local[0, 0], torch.zeros(3), atol=1e-6, rtol=0)
    # One metre along world +x, seen from a robot yawed by 0.5 rad.
    torch.testing.assert_close(local[0, 1, :2], torch.tensor([math.cos(0.5), -math.sin(0.5)]), atol=1e-6, rtol=0)
