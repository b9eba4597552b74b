import pytest

# torch and the server are imported lazily, so that the client's tests collect on a client-only
# install (no torch) too.


@pytest.fixture(scope="session")
def small_recording(tmp_path_factory):
    """A small real ``hydra-server --record`` file (hydra_server.testing.fuzz_recordings.record_session),
    shared by the tests of hostile recordings: read it, never write it."""
    pytest.importorskip("foxglove", reason="recording needs foxglove-sdk (the [server] extra)")
    from hydra_server.testing.fuzz_recordings import record_session

    return record_session(tmp_path_factory.mktemp("small_recording"))


@pytest.fixture
def tiny_config():
    from hydra_server.model.config import get_preset

    return get_preset("tiny")


@pytest.fixture
def tiny_model(tiny_config):
    import torch

    from hydra_server.model.hydra import HydraModel

    torch.manual_seed(0)
    return HydraModel(tiny_config).eval()


def make_batch(config, batch_size=2, seed=0):
    """A synthetic batch with the layout of hydra_server.training.objective (metric, robot frame)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    B, K, H = batch_size, config.context_length, config.horizon
    C, L = config.latent_channels, config.latent_size
    v = 0.5 + torch.rand(B, H + K, 1, generator=g)
    w = 0.4 * (torch.rand(B, H + K, 1, generator=g) - 0.5)
    actions = torch.cat([v, w], dim=-1)  # (B, K+H, 2)
    # Integrate a unicycle at dt, then express everything in the frame of step K-1 (= now).
    from hydra_server.model.geometry import to_frame

    dt = config.dt
    poses = torch.zeros(B, H + K, 3)
    for t in range(1, H + K):
        x, y, th = poses[:, t - 1].unbind(-1)
        vv, ww = actions[:, t - 1].unbind(-1)
        poses[:, t] = torch.stack([x + vv * dt * torch.cos(th), y + vv * dt * torch.sin(th), th + ww * dt], -1)
    poses = to_frame(poses, poses[:, K - 1])
    return {
        "hist_latents": torch.randn(B, K, C, L, L, generator=g),
        "hist_poses": poses[:, :K],
        "hist_actions": actions[:, :K],  # a_{t-K}..a_{t-1}
        "fut_latents": torch.randn(B, H, C, L, L, generator=g),
        "fut_poses": poses[:, K:],
        "fut_actions": actions[:, K - 1:K - 1 + H],  # a_t..a_{t+H-1}
    }


@pytest.fixture
def tiny_batch(tiny_config):
    return make_batch(tiny_config)
