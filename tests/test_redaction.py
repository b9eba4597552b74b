"""redact_paths, the second line of defence between a checkpoint's metadata and every client
(GetModelInfo): every path form a training machine writes loses its folders, user and host; the
file's own name, units, ratios and relative references stay, and JSON stays JSON."""

import json

import pytest

from hydra_server.model.checkpoint import ABSOLUTE_PATH, redact_paths


@pytest.mark.parametrize("text, expected", [
    # POSIX, with the characters a component may hold: spaces, +, @, :
    ("/home/john doe/models/base+v2.safetensors", "base+v2.safetensors"),
    ("init from /srv/runs/bob@gpu01/r1:final/model.safetensors today",
     "init from model.safetensors today"),
    ("/home/bob/my model.safetensors", "my model.safetensors"),
    ("/home/bob", "~"),  # the last component of a home folder is the user's name
    ("/home/john doe", "~"),
    ("/data/a/", "a"),
    # URLs: any scheme, user@host, port, query
    ("file:///home/bob/secret/vae", "vae"),
    ("ssh://gpu01/home/bob/data", "data"),
    ("sftp://bob@gpu01:2222/data/set", "set"),
    ("s3://acme-robots/datasets/run1.bag", "run1.bag"),
    ("gs://bucket/x/y.safetensors", "y.safetensors"),
    ("https://user:pw@intranet.acme:8080/m/vae?token=abc#x", "vae"),
    ("ssh://gpu01", "<redacted>"),
    ("ssh://gpu01/home/bob", "~"),
    ("fetched from s3://acme-robots", "fetched from <redacted>"),
    # scp form
    ("bob@gpu01:/data/gnm/recon", "recon"),
    ("rsync bob@gpu01:runs/x.safetensors .", "rsync x.safetensors ."),
    # Windows: drive (one or two backslashes: raw or escaped text), forward slashes, UNC
    ("C:\\Users\\bob\\data", "data"),
    ("C:\\\\Users\\\\bob\\\\data", "data"),
    ("D:/robots/run 3/x.bag", "x.bag"),
    ("C:\\Users\\bob", "~"),
    ("\\\\fileserver\\share\\bob\\x.bag", "x.bag"),
    ("\\\\fileserver\\", "<redacted>"),
    # home-relative and climbing relative paths
    ("~/models/x.safetensors", "x.safetensors"),
    ("~bob/models/x.safetensors", "x.safetensors"),
    ("../../home/bob/vae", "vae"),
    # commands: shell quoting is the delimiter, flags are not part of a path
    ("hydra-train --data '/home/john doe/d' --out /srv/r/x.safetensors --steps 3",
     "hydra-train --data 'd' --out x.safetensors --steps 3"),
    ("hydra-train --data /home/bob/a /home/bob/b --preset tiny",
     "hydra-train --data a b --preset tiny"),
    ("cmd --data=/home/bob/a && cmd --resume /r/x.safetensors",
     "cmd --data=a && cmd --resume x.safetensors"),
    ("hydra-train --data '/home/o'\"'\"'brien/d' --steps 1", "hydra-train --data 'd' --steps 1"),
    ("a\n/home/bob/x\nb", "a\nx\nb"),
])
def test_each_path_form_loses_its_folders(text, expected):
    assert redact_paths(text) == expected
    assert redact_paths(expected) == expected  # idempotent
    assert ABSOLUTE_PATH.search(expected) is None  # what scripts/make_demo.py checks after redacting


@pytest.mark.parametrize("text", [
    "0.8 m/s", "1/2", "and/or", "DLP 10/10", "2024/01/02", "km / h", "a // b", "/", "/data",
    "DATA/gnm/run_0", "OUT/run.safetensors", "runs/x.safetensors", "./a/b", "2.13.0+cpu",
    "bob@example.com", "see bob@example.com: hi", "| 10/10 | 0.8 m/s |", "ratio 3:4",
])
def test_text_that_is_no_absolute_path_stays(text):
    assert redact_paths(text) == text


def test_json_stays_json_with_every_string_redacted():
    value = {"dirs": ["/home/john doe/data", "C:\\Users\\bob\\d2", "DATA/d3"], "speed": "0.8 m/s",
             "split": "1/2", "n": 3, "x": 0.1, "parent": {"source": "checkpoint /home/bob/r/a b.safetensors"},
             "/home/bob/key": "ssh://gpu01/home/bob/data"}
    text = json.dumps(value, sort_keys=True)
    out = redact_paths(text)
    assert json.loads(out) == {"dirs": ["data", "d2", "DATA/d3"], "speed": "0.8 m/s", "split": "1/2", "n": 3,
                               "x": 0.1, "parent": {"source": "checkpoint a b.safetensors"}, "key": "data"}
    assert "bob" not in out and "john" not in out
    # JSON escapes are no separators: a quote or a newline after a path keeps the JSON valid
    text = json.dumps({"a": "/home/bob/x\"y", "b": "/home/bob/x\ny"})
    assert json.loads(redact_paths(text)) == {"a": "x\"y", "b": "x\ny"}
    # nothing to redact: the text is returned as it was, formatting and all
    same = '{"b": 1,  "a": "0.8 m/s"}'
    assert redact_paths(same) is same or redact_paths(same) == same


def test_hostile_text_is_redacted_in_linear_time():
    import time

    for text in ("/a" + " b" * 50_000, "/" + "a " * 50_000 + "/", "[" * 100_000, "x:" * 50_000,
                 "'/" + "a" * 100_000, "a@" * 50_000 + ":/x"):
        t0 = time.perf_counter()
        redact_paths(text)
        assert time.perf_counter() - t0 < 2.0, text[:20]


def test_get_model_info_shows_no_folder_user_or_host(tiny_model, tmp_path):
    """The served metadata (loading.load_model, what GetModelInfo hands every client)."""
    from hydra_server.model.checkpoint import save_checkpoint
    from hydra_server.model.loading import load_model

    leaks = {
        "init_from": "/home/john doe/models/base+v2.safetensors",
        "vae": json.dumps({"source": "diffusers folder file:///home/bob/secret/vae"}),
        "data": json.dumps({"dirs": ["ssh://gpu01/home/bob/data", "C:\\Users\\bob\\data"]}),
        "command": "hydra-train --data '/home/john doe/d' --init bob@gpu01:/srv/base.safetensors",
    }
    path = save_checkpoint(tiny_model, tmp_path / "m.safetensors", leaks)
    shown = load_model(str(path), "cpu").metadata
    for key in leaks:
        for secret in ("home", "john", "bob", "gpu01", "Users", "srv", "secret"):
            assert secret not in shown[key], (key, shown[key])
    assert shown["init_from"] == "base+v2.safetensors"
    assert json.loads(shown["data"]) == {"dirs": ["data", "data"]}
    assert shown["command"] == "hydra-train --data 'd' --init base.safetensors"
