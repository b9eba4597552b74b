"""Real ROS 1 / ROS 2 (sqlite3, MCAP) bags written with rosbags' own writers: a robot drives a
known unicycle path, publishing images, odometry and commands. Shared by the bag tests."""

import math

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

__all__ = ["T0", "drive_cmd", "write_bag"]

T0 = 1000.0  # bag start, seconds


def drive_cmd(t):
    """Piecewise-constant command, changing every 2 s: (v, w)."""
    piece = np.floor(np.asarray(t) / 2.0).astype(int)
    return np.stack([0.4 + 0.1 * (piece % 3), 0.3 * np.sin(piece)], axis=-1)


def _path(cmd, duration, dt=0.001):
    """Times and poses (x, y, yaw) of the robot under ``cmd`` (fine Euler steps, mid-step yaw)."""
    t = np.arange(0, duration + dt / 2, dt)
    a = cmd(t)
    yaw = np.concatenate([[0.0], np.cumsum(a[:-1, 1] * dt)])
    mid = yaw[:-1] + a[:-1, 1] * dt / 2
    x = np.concatenate([[0.0], np.cumsum(a[:-1, 0] * dt * np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(a[:-1, 0] * dt * np.sin(mid))])
    return t, np.stack([x, y, yaw], axis=1)


def _stamp(ts, t):
    ns = int(round((T0 + t) * 1e9))
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), ns


def write_bag(path, fmt="sqlite3", *, cmd=drive_cmd, duration=20.0, image_rate=10.0, odom_rate=50.0, cmd_rate=10.0,
              size=32, compressed=False, stamped=False, drop_images=None, topics=None):
    """A bag of the robot driving ``cmd``: images, odometry and commands; returns the path's (t, poses)."""
    ts = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    T = ts.types
    tp = {"image": "/camera/image_raw", "odom": "/odom", "cmd": "/cmd_vel", **(topics or {})}

    def header(t):
        stamp, _ = _stamp(ts, t)
        extra = {"seq": 0} if fmt == "ros1" else {}
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="base", **extra)

    t_path, poses = _path(cmd, duration)
    msgs = []  # (t, key, msgtype, message)
    for i in range(int(round(duration * image_rate)) + 1):
        t = i / image_rate
        if drop_images and drop_images[0] < t < drop_images[1]:
            continue
        img = np.full((size, size, 3), (i * 5) % 200 + 20, np.uint8)
        if compressed:
            data = np.frombuffer(cv2.imencode(".jpg", img)[1].tobytes(), np.uint8)
            m = T["sensor_msgs/msg/CompressedImage"](header=header(t), format="jpeg", data=data)
            msgs.append((t, "image", "sensor_msgs/msg/CompressedImage", m))
        else:
            m = T["sensor_msgs/msg/Image"](header=header(t), height=size, width=size, encoding="rgb8",
                                           is_bigendian=0, step=size * 3, data=img.reshape(-1))
            msgs.append((t, "image", "sensor_msgs/msg/Image", m))
    for i in range(int(round(duration * odom_rate)) + 1):
        t = i / odom_rate
        x, y, yaw = poses[min(int(round(t / 0.001)), len(poses) - 1)]
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        m = T["nav_msgs/msg/Odometry"](
            header=header(t), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))
        msgs.append((t, "odom", "nav_msgs/msg/Odometry", m))
    for i in range(int(round(duration * cmd_rate)) + 1):
        t = i / cmd_rate
        v, w = cmd(t)
        tw = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=float(v), y=0.0, z=0.0),
                                          angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(w)))
        if stamped:
            msgs.append((t, "cmd", "geometry_msgs/msg/TwistStamped",
                         T["geometry_msgs/msg/TwistStamped"](header=header(t), twist=tw)))
        else:
            msgs.append((t, "cmd", "geometry_msgs/msg/Twist", tw))
    msgs.sort(key=lambda m: m[0])
    types = {k: next(m[2] for m in msgs if m[1] == k) for k in ("image", "odom", "cmd")}
    if fmt == "ros1":
        writer, ser = Writer1(path), ts.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer, ser = Writer2(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    with writer:
        conns = {k: writer.add_connection(tp[k], types[k], typestore=ts) for k in types}
        for t, key, msgtype, m in msgs:
            writer.write(conns[key], _stamp(ts, t)[1], ser(m, msgtype))
    return t_path, poses
