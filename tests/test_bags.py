"""hydra-data convert-bag on real bags written with rosbags' own writers (ROS 1, ROS 2 sqlite3 and
MCAP): a robot drives a known unicycle path, and the GNM folders must load, hold the 4 Hz frames,
the path's poses and the commanded (v, w); gaps and reversals split, bad bags fail clearly."""

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from bagfactory import drive_cmd, write_bag  # noqa: E402

from hydra_server.training import data_cli  # noqa: E402
from hydra_server.training.bags import (  # noqa: E402
    MAX_METADATA_BYTES,
    BagConfig,
    BagError,
    convert_bag,
    convert_bags,
)


def _load(out):
    from hydra_server.training.gnm import load_trajectories

    return load_trajectories([out], dt=0.25)


@pytest.mark.parametrize("fmt,compressed,stamped", [("ros1", False, False), ("sqlite3", True, False),
                                                    ("mcap", False, True)])
def test_converted_bag_loads_with_the_path_and_commands(tmp_path, fmt, compressed, stamped):
    bag = tmp_path / ("run.bag" if fmt == "ros1" else "run")
    t_path, poses = write_bag(bag, fmt, compressed=compressed, stamped=stamped)
    summary = convert_bags([bag], tmp_path / "out")
    assert summary["segments"] == 1 and summary["frames"] == 81  # 20 s at 4 Hz, both ends
    (traj,) = _load(tmp_path / "out")
    assert len(traj) == 81 and traj.actions_source == "actions.npy"
    ticks = np.arange(81) * 0.25
    expected = poses[np.round(ticks / 0.001).astype(int)]
    np.testing.assert_allclose(traj.poses[:, :2], expected[:, :2], atol=1e-3)
    np.testing.assert_allclose(traj.poses[:, 2], expected[:, 2], atol=1e-3)
    np.testing.assert_allclose(traj.actions, drive_cmd(ticks), atol=1e-9)
    # Frame k is the image at or before tick k: image floor(2.5 k), whose grey level encodes its index.
    for k in (0, 1, 7, 80):
        grey = cv2.imread(str(traj.images[k]), cv2.IMREAD_GRAYSCALE)
        assert grey.shape == (32, 32)
        assert abs(float(grey.mean()) - ((int(2.5 * k) * 5) % 200 + 20)) < 3
    info = json.loads((tmp_path / "out" / "dataset.json").read_text())
    assert info["bags"][0]["trajectories"] == ["run_0"] and info["frames"] == 81


def test_an_image_gap_splits_into_two_trajectories(tmp_path):
    write_bag(tmp_path / "gap", drop_images=(8.0, 10.5))
    s = convert_bag(tmp_path / "gap", tmp_path / "out")
    # Ticks 0..8 s (33 frames) and 10.5..20 s (39 frames); the ticks in between have no fresh image.
    assert s["trajectories"] == ["gap_0", "gap_1"] and s["segment_frames"] == [33, 39]
    assert s["dropped"]["ticks_without_image"] == 9
    assert [len(t) for t in _load(tmp_path / "out")] == [33, 39]


def test_a_reversal_splits(tmp_path):
    def cmd(t):
        t = np.asarray(t)
        return np.stack([np.where((t >= 10) & (t < 12), -0.5, 0.5), np.zeros_like(t, float)], axis=-1)

    write_bag(tmp_path / "rev", cmd=cmd, duration=22.0)
    s = convert_bag(tmp_path / "rev", tmp_path / "out", BagConfig())
    # Forward to 10 s (41 frames), backward 10..12 s (single-frame pieces, dropped), forward 12..22 s.
    assert s["segment_frames"] == [41, 41]
    assert s["dropped"]["backward_steps"] == 8 and s["dropped"]["short_segments"] == 7


def test_no_usable_segment_writes_nothing(tmp_path, capsys):
    write_bag(tmp_path / "short", duration=3.0)
    out = tmp_path / "out"
    assert data_cli.main(["convert-bag", str(tmp_path / "short"), "--out", str(out)]) == 0
    assert "no usable segment" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["dataset.json"]
    assert json.loads((out / "dataset.json").read_text())["bags_without_segments"] == ["short"]


def test_missing_topic_names_it(tmp_path, capsys):
    write_bag(tmp_path / "b", duration=2.0, topics={"odom": "/wheel_odom"})
    with pytest.raises(ValueError, match=r"odometry topic '/odom' is missing .*/wheel_odom"):
        convert_bag(tmp_path / "b", tmp_path / "out")
    assert data_cli.main(["convert-bag", str(tmp_path / "b"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'/odom' is missing" in err and str(tmp_path / "b") in err
    assert data_cli.main(["convert-bag", str(tmp_path / "b"), "--out", str(tmp_path / "o2"),
                          "--odom-topic", "/wheel_odom"]) == 0


def test_wrong_type_and_unreadable_bag(tmp_path, capsys):
    write_bag(tmp_path / "b", duration=2.0, topics={"image": "/odom", "odom": "/camera/image_raw"})
    with pytest.raises(ValueError, match=r"b: image topic '/camera/image_raw' has type nav_msgs/msg/Odometry, expected sensor_msgs"):
        convert_bag(tmp_path / "b", tmp_path / "out")
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    assert data_cli.main(["convert-bag", str(tmp_path / "junk.bag"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "junk.bag: cannot read bag" in err


def test_config_names_the_bad_field():
    with pytest.raises(ValueError, match=r"BagConfig.rate=0"):
        BagConfig(rate=0)
    with pytest.raises(ValueError, match=r"BagConfig.min_frames=1"):
        BagConfig(min_frames=1)


def test_the_trainer_reads_a_converted_bag(tmp_path):
    pytest.importorskip("torch")
    from hydra_server.training.trainer import train

    write_bag(tmp_path / "run", "mcap", duration=12.0, size=32)
    convert_bags([tmp_path / "run"], tmp_path / "data")
    train("tiny", [tmp_path / "data"], tmp_path / "ckpt.safetensors", steps=2, vae_steps=2, progress=False,
          log=lambda m: None)
    assert (tmp_path / "ckpt.safetensors").stat().st_size > 0


# --- hostile and careless input: one line naming the file, nothing left behind --------------------
def _cli(capsys, *args):
    code = data_cli.main(["convert-bag", *map(str, args)])
    err = capsys.readouterr().err
    return code, err


def test_a_corrupt_metadata_yaml_is_one_line_naming_the_file_and_the_place(tmp_path, capsys):
    write_bag(tmp_path / "b", duration=2.0)
    (tmp_path / "b" / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [5\n  x: : :\n")
    code, err = _cli(capsys, tmp_path / "b", "--out", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1, err
    assert f"{tmp_path / 'b' / 'metadata.yaml'}: not valid YAML: " in err and "at line 3, column 4" in err
    (tmp_path / "b" / "metadata.yaml").write_text("- just\n- a list\n")
    with pytest.raises(BagError, match=r"metadata.yaml: field 'rosbag2_bagfile_information': missing"):
        convert_bags([tmp_path / "b"], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_metadata_yaml_is_capped_before_it_is_read(tmp_path):
    write_bag(tmp_path / "b", duration=2.0)
    meta = tmp_path / "b" / "metadata.yaml"
    text = meta.read_text()
    pad = MAX_METADATA_BYTES - len(text.encode()) - 1
    meta.write_text(text + "#" + " " * (pad - 1) + "\n")  # at the limit: read (a 2 s bag keeps no segment)
    assert meta.stat().st_size == MAX_METADATA_BYTES
    assert convert_bag(tmp_path / "b", tmp_path / "out")["trajectories"] == []
    meta.write_text(text + "#" + " " * pad + "\n")
    with pytest.raises(BagError, match=rf"metadata.yaml: {MAX_METADATA_BYTES + 1} bytes, over the "
                                       rf"{MAX_METADATA_BYTES}-byte limit"):
        convert_bag(tmp_path / "b", tmp_path / "out")


def test_an_empty_bag_folder_names_its_missing_metadata(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, err = _cli(capsys, tmp_path / "empty", "--out", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1
    assert f"{tmp_path / 'empty' / 'metadata.yaml'}: missing" in err
    code, err = _cli(capsys, tmp_path / "nothing", "--out", tmp_path / "out")
    assert code == 2 and f"{tmp_path / 'nothing'}: no such bag" in err
    assert not (tmp_path / "out").exists()


def test_a_failed_conversion_leaves_nothing_behind(tmp_path, capsys):
    write_bag(tmp_path / "good", duration=8.0)
    write_bag(tmp_path / "bad", duration=8.0, topics={"odom": "/wheel_odom"})
    out = tmp_path / "new" / "out"
    code, err = _cli(capsys, tmp_path / "good", tmp_path / "bad", "--out", out)
    assert code == 2 and "'/odom' is missing" in err
    assert not (tmp_path / "new").exists()  # the good bag's trajectory, out and its new parent: gone
    # an --out that was there keeps what it held
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    assert _cli(capsys, tmp_path / "good", tmp_path / "bad", "--out", out)[0] == 2
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_out_on_an_existing_file_names_out(tmp_path, capsys):
    write_bag(tmp_path / "good", duration=8.0)
    (tmp_path / "taken").write_text("x")
    code, err = _cli(capsys, tmp_path / "good", "--out", tmp_path / "taken")
    assert code == 2 and err.count("\n") == 1
    assert f"--out {tmp_path / 'taken'}: exists and is not a directory" in err
    with pytest.raises(BagError, match=r"out '.*taken' exists and is not a directory"):
        convert_bags([tmp_path / "good"], tmp_path / "taken")
    assert (tmp_path / "taken").read_text() == "x"


def test_dataset_json_names_bags_by_name_and_digest(tmp_path):
    from hydra_server.training.provenance import digest_of

    write_bag(tmp_path / "robot", "mcap", duration=8.0)
    convert_bags([tmp_path / "robot"], tmp_path / "out")
    text = (tmp_path / "out" / "dataset.json").read_text()
    assert str(tmp_path) not in text
    assert json.loads(text)["bags"][0]["bag"] == {"name": "robot", "digest": digest_of(tmp_path / "robot")}
