"""A training run writes no path of its machine: data, checkpoints and VAEs are named under a root
(DATA/, RUNS/) on command lines and by name and digest in JSON, so the unredacted metadata of a
run that lived under ``/.../john doe/`` holds neither that folder nor any other absolute path;
a checkpoint written before (absolute paths everywhere) still resumes, and its paths do not pass
into the child's metadata."""

import json
import shlex
import shutil

import pytest

from hydra_server.model.checkpoint import ABSOLUTE_PATH, read_checkpoint_metadata
from hydra_server.training.provenance import dataset_refs, digest_of, portable_command
from hydra_server.training.synthetic import write_synthetic_gnm

QUIET = {"progress": False, "log": lambda message: None}
FAST = {"warmup_steps": 1, "val_every": 1, "seed": 0}
# What never is a path but the configs and reports hold (the configs go to no client anyway).
NOT_TEXT = ("model_config", "vae_config")


def _leaks(meta, *secrets):
    """Keys of ``meta`` that hold an absolute path or one of ``secrets``."""
    return {k: v for k, v in meta.items()
            if k not in NOT_TEXT and (ABSOLUTE_PATH.search(v) or any(s in v for s in secrets))}


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A user's folder with a space, + and @ in it, holding data and a first checkpoint."""
    from hydra_server.training.trainer import train

    root = tmp_path_factory.mktemp("users") / "john doe+x@lab"
    write_synthetic_gnm(root / "data", n_trajectories=4, length=24, seed=0)
    base = root / "runs" / "base.safetensors"
    base.parent.mkdir(parents=True)
    typed = shlex.join(["hydra-train", "--data", str(root / "data"), "--preset", "tiny", "--out", str(base),
                        "--steps", "2"])  # as hydra-train records it
    train("tiny", [root / "data"], base, steps=2, vae_steps=1, command=typed, **FAST, **QUIET)
    return root, base


def test_a_run_names_its_files_by_root_and_digest(home):
    root, base = home
    meta = read_checkpoint_metadata(base)  # as the trainer wrote it, unredacted
    assert _leaks(meta, str(root), "john doe") == {}
    (ref,) = json.loads(meta["data"])["dirs"]
    assert ref["name"] == "data" and ref["trajectories"] == 4 and ref["digest"].startswith("sha256:")
    assert "--data DATA/data" in meta["reproduce"] and "--out RUNS/base.safetensors" in meta["reproduce"]
    assert meta["command"] == "hydra-train --data DATA/data --preset tiny --out RUNS/base.safetensors --steps 2"


def test_init_and_vae_references_name_file_and_digest(home, tmp_path):
    from hydra_server.training.trainer import train

    root, base = home
    digest = digest_of(base)
    tuned = train(None, [root / "data"], tmp_path / "tuned.safetensors", steps=1, init=base, **FAST, **QUIET)
    meta = read_checkpoint_metadata(tuned.checkpoint)
    assert _leaks(meta, str(root), "john doe", str(tmp_path)) == {}
    assert json.loads(meta["init_from"]) == {"name": "base.safetensors", "digest": digest}
    assert json.loads(meta["vae"])["source"] == "init checkpoint RUNS/base.safetensors"
    assert json.loads(meta["vae"])["digest"] == digest
    assert "--init RUNS/base.safetensors" in meta["reproduce"]
    given = train("tiny", [root / "data"], tmp_path / "given.safetensors", steps=1, vae=base, **FAST, **QUIET)
    meta = read_checkpoint_metadata(given.checkpoint)
    assert _leaks(meta, str(root), "john doe") == {}
    assert json.loads(meta["vae"]) == {"source": "checkpoint RUNS/base.safetensors", "digest": digest}
    assert "--vae RUNS/base.safetensors" in meta["reproduce"]


def test_the_data_digest_names_the_data_not_where_it_lies(home, tmp_path):
    from hydra_server.training.gnm import load_trajectories

    root, _ = home
    copy = tmp_path / "elsewhere" / "data"
    shutil.copytree(root / "data", copy)
    here, there = (dataset_refs([d], load_trajectories([d])) for d in (root / "data", copy))
    assert here == there  # same files, another machine's folder: the same reference
    (copy / "traj_000" / "3.jpg").write_bytes(b"x")  # a frame replaced
    assert dataset_refs([copy], load_trajectories([copy])) != here
    # two directories: each names its own trajectories
    write_synthetic_gnm(tmp_path / "more", n_trajectories=2, length=24, seed=1)
    refs = dataset_refs([root / "data", tmp_path / "more"], load_trajectories([root / "data", tmp_path / "more"]))
    assert [r["trajectories"] for r in refs] == [4, 2] and refs[0] == here[0]


def _as_old_trainer_wrote_it(path, root):
    """Rewrite a checkpoint's metadata the way the trainer wrote it before: absolute paths."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (a safe_open handle)
        meta = dict(f.metadata())
    data = json.loads(meta["data"])
    data["dirs"] = [str(root / "data")]
    meta["data"] = json.dumps(data, sort_keys=True)
    meta["reproduce"] = shlex.join(["hydra-train", "--data", str(root / "data"), "--preset", "tiny", "--out",
                                    str(path), "--steps", "2", "--vae", str(root / "vae.safetensors")])
    meta["command"] = meta["reproduce"]
    meta["vae"] = json.dumps({"source": f"checkpoint {root / 'vae.safetensors'}"})
    save_file(tensors, str(path), metadata=meta)


def test_a_checkpoint_with_absolute_paths_still_resumes(home, tmp_path):
    from hydra_server.training.trainer import optimizer_path, train

    root, base = home
    old = tmp_path / "old.safetensors"
    shutil.copy(base, old)
    shutil.copy(optimizer_path(base), optimizer_path(old))
    _as_old_trainer_wrote_it(old, root)
    lines = []
    resumed = train(None, [root / "data"], tmp_path / "resumed.safetensors", steps=1, resume=old, **FAST,
                    progress=False, log=lines.append)
    assert resumed.start_step == 2 and resumed.steps == 3 and resumed.optimizer_restored
    assert not [line for line in lines if "data differs" in line]  # old metadata: nothing to compare
    meta = read_checkpoint_metadata(resumed.checkpoint)
    assert _leaks(meta, str(root), "john doe", str(tmp_path)) == {}
    assert meta["reproduce"].startswith(
        "hydra-train --data DATA/data --preset tiny --out RUNS/old.safetensors --steps 2 --vae RUNS/vae.safetensors && ")
    assert json.loads(meta["vae"])["parent"] == {"source": "checkpoint vae.safetensors"}
    assert json.loads(meta["resumed_from"])["name"] == "old.safetensors"


def test_resume_on_other_data_says_so(home, tmp_path):
    from hydra_server.training.trainer import optimizer_path, train

    root, base = home
    write_synthetic_gnm(tmp_path / "other", n_trajectories=4, length=24, seed=5)
    for data, warned in ((root / "data", False), (tmp_path / "other", True)):
        lines = []
        out = tmp_path / f"r_{warned}.safetensors"
        shutil.copy(base, out)
        shutil.copy(optimizer_path(base), optimizer_path(out))
        train(None, [data], out, steps=1, resume=out, **FAST, progress=False, log=lines.append)
        assert any("data differs from the resumed checkpoint's" in line for line in lines) == warned, lines


@pytest.mark.parametrize("text, expected", [
    ("hydra-train --data /home/bob/a '/home/john doe/b' --preset tiny --out /srv/x.safetensors  # NOTE: y",
     "hydra-train --data DATA/a DATA/b --preset tiny --out RUNS/x.safetensors  # NOTE: y"),
    ("hydra-train --data=/d/e '--resume=C:\\runs\\r.safetensors' --init ~/base.safetensors",
     "hydra-train --data=DATA/e --resume=RUNS/r.safetensors --init RUNS/base.safetensors"),
    ("hydra-train --data data/sim --out runs/x.safetensors --init demo",
     "hydra-train --data data/sim --out runs/x.safetensors --init demo"),  # relative: as typed
    ("hydra-sim record --out /home/bob/d && hydra-train --data /home/bob/d --latent-cache /scratch/c",
     "hydra-sim record --out d && hydra-train --data DATA/d --latent-cache RUNS/c"),
    ("hydra-train --data '/srv/data/x", "hydra-train --data 'x"),  # no structure: redacted
])
def test_portable_command(text, expected):
    assert portable_command(text) == expected
    assert portable_command(expected) == expected
