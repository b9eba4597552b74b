"""The model package imports on first use: its config and the commands' --help need no torch."""

import subprocess
import sys

import pytest

pytest.importorskip("torch")


def _no_torch(code: str) -> None:
    full = f"import sys\n{code}\nassert 'torch' not in sys.modules, 'torch imported'\nprint('ok')"
    out = subprocess.run([sys.executable, "-c", full], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr


def test_model_config_needs_no_torch():
    _no_torch("import hydra_server.model as m\nfrom hydra_server.model.config import get_preset\n"
              "assert get_preset('tiny').horizon > 0\nassert 'HydraConfig' in m.__all__")


@pytest.mark.parametrize("module", ["hydra_server.training.cli", "hydra_server.training.data_cli",
                                    "hydra_server.serving.cli", "hydra_server.serving.recording.replay"])
def test_command_help_needs_no_torch(module):
    _no_torch("import contextlib, io, importlib\n"
              f"cli = importlib.import_module({module!r})\n"
              "with contextlib.redirect_stdout(io.StringIO()):\n"
              "    try:\n        cli.main(['--help'])\n    except SystemExit as e:\n        assert e.code == 0\n")


def test_model_attributes_resolve_on_use():
    import hydra_server.model as m
    from hydra_server.model.hydra import HydraModel

    assert m.HydraModel is HydraModel
    assert callable(m.load_model)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        m.nope  # noqa: B018
