"""ROS bags: the real Husky bag, round trips of EuRoC data through all three formats."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.asl import load_sequence
from lbdu_gtsam.io.rosbag import iter_images, load_bag, write_bag

FORMATS = {"ros1": "v.bag", "ros2": "v_sqlite", "ros2-mcap": "v_mcap"}


def test_husky_bag_against_plain_rosbag1_reader(data_root: Path) -> None:
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore

    path = data_root / "rosbag/husky_imu_gps.bag"
    seq = load_bag(path)
    ts = get_typestore(Stores.ROS1_NOETIC)
    t, w, a = [], [], []
    with Reader(path) as r:
        conns = [c for c in r.connections if c.topic == "/imu/data"]
        for c, _, raw in r.messages(connections=conns):
            m = ts.deserialize_ros1(raw, c.msgtype)
            t.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            w.append([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z])
            a.append([m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z])
    assert seq.imu.t_ns.tolist() == t and len(t) == 11865
    np.testing.assert_array_equal(seq.imu.gyro_radps, w)
    np.testing.assert_array_equal(seq.imu.accel_mps2, a)
    assert seq.imu.rate_hz == pytest.approx(30.0, rel=0.01)
    assert seq.duration_s == pytest.approx(395.3, abs=0.1)
    # Wheel odometry is no ground truth unless asked for; no camera in this bag.
    assert seq.gt is None and seq.cam_t_ns is None and seq.dataset == "bag"
    assert any("/husky_velocity_controller/odom" in n for n in seq.notes)
    odom = load_bag(path, gt_topic="/husky_velocity_controller/odom").gt
    assert len(odom) == 3952 and odom.v_WB is not None
    with pytest.raises(DataError, match=r"field 'gt_topic': topic '/fix' is "
                       r"sensor_msgs/msg/NavSatFix; expected one of"):
        load_bag(path, gt_topic="/fix")
    with pytest.raises(DataError, match=r"no image topic.*/imu/data \(sensor_msgs/msg/Imu\)"):
        next(iter_images(path))


@pytest.mark.parametrize("to", sorted(FORMATS))
def test_euroc_round_trip(tmp_path: Path, euroc_root: Path, to: str,
                          capsys: pytest.CaptureFixture) -> None:
    src = euroc_root / "V1_02_medium"
    out = tmp_path / FORMATS[to]
    assert main(["convert", str(src), "--to", to, "--out", str(out), "--duration", "20"]) == 0
    assert "wrote" in capsys.readouterr().out
    bag = load_bag(out)
    asl = load_sequence(src)
    t_end = asl.t0_ns + 20 * 10**9  # the window, sliced here independently
    i = asl.imu.t_ns < t_end
    assert bag.imu.t_ns.tolist() == asl.imu.t_ns[i].tolist() and len(bag.imu) == 4000
    np.testing.assert_array_equal(bag.imu.gyro_radps, asl.imu.gyro_radps[i])
    np.testing.assert_array_equal(bag.imu.accel_mps2, asl.imu.accel_mps2[i])
    g = asl.gt.t_ns < t_end
    assert bag.gt.t_ns.tolist() == asl.gt.t_ns[g].tolist()
    np.testing.assert_array_equal(bag.gt.p_WB, asl.gt.p_WB[g])
    np.testing.assert_allclose(bag.gt.q_WB_wxyz, asl.gt.q_WB_wxyz[g], rtol=0, atol=1e-15)
    # Velocity went through the body frame (ROS twist convention) and back.
    np.testing.assert_allclose(bag.gt.v_WB, asl.gt.v_WB[g], rtol=0, atol=1e-14)
    c = asl.cam_t_ns < t_end
    assert bag.cam_t_ns.tolist() == asl.cam_t_ns[c].tolist()
    np.testing.assert_allclose(bag.calib.T_BC, asl.calib.T_BC, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(bag.calib.intrinsics, asl.calib.intrinsics)
    np.testing.assert_array_equal(bag.calib.distortion, asl.calib.distortion)
    assert bag.calib.resolution == asl.calib.resolution


@pytest.mark.parametrize("to", sorted(FORMATS))
def test_v1_01_images_round_trip(tmp_path: Path, euroc_root: Path, to: str) -> None:
    src = euroc_root / "V1_01_easy"
    out = tmp_path / FORMATS[to]
    assert main(["convert", str(src), "--to", to, "--out", str(out), "--duration", "5"]) == 0
    asl = load_sequence(src)
    frames = list(iter_images(out))
    assert len(frames) == 95
    for (t, img), p in zip(frames, asl.image_paths):
        assert t == int(p.stem)
        np.testing.assert_array_equal(img, cv2.imread(str(p), cv2.IMREAD_UNCHANGED))
    bag = load_bag(out, image_dir=tmp_path / "png")
    assert len(bag.cam_t_ns) == 100 and len(bag.image_paths) == 95  # 5 s at 20 Hz
    np.testing.assert_array_equal(cv2.imread(str(bag.image_paths[-1]), cv2.IMREAD_UNCHANGED),
                                  cv2.imread(str(asl.image_paths[-1]), cv2.IMREAD_UNCHANGED))


def _handmade_bag(path: Path) -> None:
    """ROS2 bag with two IMUs, a Leica point and a one-child TF topic."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(t: int) -> object:
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=t // 10**9, nanosec=t % 10**9), frame_id="w")

    def vec(x: float) -> object:
        return T["geometry_msgs/msg/Vector3"](x=x, y=2 * x, z=3 * x)

    with Writer(path, version=9) as w:
        imus = [w.add_connection(n, "sensor_msgs/msg/Imu", typestore=ts)
                for n in ("/imu0", "/imu1")]
        leica = w.add_connection("/leica/position", "geometry_msgs/msg/PointStamped", typestore=ts)
        tf = w.add_connection("/vicon/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8)
        for k in range(10):
            t = 10**18 + k * 5_000_000
            for j, c in enumerate(imus):
                m = T["sensor_msgs/msg/Imu"](
                    header=header(t), orientation=q, orientation_covariance=np.zeros(9),
                    angular_velocity=vec(k + 10 * j), angular_velocity_covariance=np.zeros(9),
                    linear_acceleration=vec(-k), linear_acceleration_covariance=np.zeros(9))
                w.write(c, t, ts.serialize_cdr(m, m.__msgtype__))
            pt = T["geometry_msgs/msg/PointStamped"](
                header=header(t), point=T["geometry_msgs/msg/Point"](x=k, y=0.0, z=1.0))
            w.write(leica, t, ts.serialize_cdr(pt, pt.__msgtype__))
            tr = T["geometry_msgs/msg/TransformStamped"](
                header=header(t), child_frame_id="body",
                transform=T["geometry_msgs/msg/Transform"](translation=vec(k), rotation=q))
            msg = T["tf2_msgs/msg/TFMessage"](transforms=[tr])
            w.write(tf, t, ts.serialize_cdr(msg, msg.__msgtype__))


def test_topic_choice_point_and_tf_groundtruth(tmp_path: Path) -> None:
    path = tmp_path / "hand"
    _handmade_bag(path)
    with pytest.raises(DataError, match=r"field 'imu_topic': several imu topics: /imu0 "
                       r"\(sensor_msgs/msg/Imu\), /imu1 .*choose one with imu_topic="):
        load_bag(path)
    with pytest.raises(DataError, match=r"several gt topics: /leica/position .*/vicon/tf"):
        load_bag(path, imu_topic="/imu1")
    leica = load_bag(path, imu_topic="/imu1", gt_topic="/leica/position")
    np.testing.assert_array_equal(leica.imu.gyro_radps[:, 0], np.arange(10) + 10)
    np.testing.assert_array_equal(leica.gt.p_WB[:, 0], np.arange(10))
    # Position only: the orientation is NaN, never a made-up identity.
    assert np.isnan(leica.gt.q_WB_wxyz).all()
    assert any("position only" in n for n in leica.notes)
    # Written back, a position-only ground truth stays a PointStamped topic.
    again = load_bag(write_bag(leica, tmp_path / "leica.bag", "ros1")).gt
    np.testing.assert_array_equal(again.p_WB, leica.gt.p_WB)
    assert np.isnan(again.q_WB_wxyz).all()
    vicon = load_bag(path, imu_topic="/imu0", gt_topic="/vicon/tf").gt
    np.testing.assert_allclose(vicon.q_WB_wxyz, np.tile([0.8, 0.0, 0.0, 0.6], (10, 1)))
    np.testing.assert_array_equal(vicon.p_WB[:, 1], 2.0 * np.arange(10))
    with pytest.raises(DataError, match=r"no topic '/nope' \(candidates for gt:"):
        load_bag(path, imu_topic="/imu0", gt_topic="/nope")


def _camera_bag(path: Path, *, gyro_x: float = 0.1, model: str = "plumb_bob",
                d: tuple[float, ...] = (-0.28, 0.07, 2e-4, 2e-5, 0.0),
                tf_parent: str = "imu0") -> None:
    """ROS2 bag: 5 IMU messages (frame imu0; the third with gyro x = ``gyro_x``), one
    CameraInfo (frame cam0) and the /tf_static transform ``tf_parent`` -> cam0."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(t: int, frame: str) -> object:
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=t // 10**9, nanosec=t % 10**9), frame_id=frame)

    def vec(x: float, y: float = 0.0, z: float = 0.0) -> object:
        return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8)
    with Writer(path, version=9) as w:
        imu = w.add_connection("/imu0", "sensor_msgs/msg/Imu", typestore=ts)
        info = w.add_connection("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        t0 = 10**18
        tr = T["geometry_msgs/msg/TransformStamped"](
            header=header(t0, tf_parent), child_frame_id="cam0",
            transform=T["geometry_msgs/msg/Transform"](translation=vec(0.1, 0.2, 0.3), rotation=q))
        msg = T["tf2_msgs/msg/TFMessage"](transforms=[tr])
        w.write(tf, t0, ts.serialize_cdr(msg, msg.__msgtype__))
        for k in range(5):
            t = t0 + k * 5_000_000
            m = T["sensor_msgs/msg/Imu"](
                header=header(t, "imu0"), orientation=q, orientation_covariance=np.zeros(9),
                angular_velocity=vec(gyro_x if k == 2 else 0.1),
                angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(0.0, 0.0, 9.81),
                linear_acceleration_covariance=np.zeros(9))
            w.write(imu, t, ts.serialize_cdr(m, m.__msgtype__))
        K = np.array([458.654, 0.0, 367.215, 0.0, 457.296, 248.375, 0.0, 0.0, 1.0])
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                     do_rectify=False)
        for k in range(3):
            t = t0 + k * 50_000_000
            ci = T["sensor_msgs/msg/CameraInfo"](
                header=header(t, "cam0"), height=480, width=752, distortion_model=model,
                d=np.asarray(d, dtype=np.float64), k=K, r=np.eye(3).ravel(),
                p=np.c_[K.reshape(3, 3), np.zeros(3)].ravel(), binning_x=0, binning_y=0, roi=roi)
            w.write(info, t, ts.serialize_cdr(ci, ci.__msgtype__))


def test_camera_calibration_from_bag(tmp_path: Path) -> None:
    _camera_bag(tmp_path / "ok")
    seq = load_bag(tmp_path / "ok")
    assert seq.gt is None  # /tf_static is calibration, never taken as ground truth
    c = seq.calib
    assert c.distortion_model == "radtan"
    np.testing.assert_array_equal(c.distortion, [-0.28, 0.07, 2e-4, 2e-5])
    np.testing.assert_array_equal(c.intrinsics, [458.654, 457.296, 367.215, 248.375])
    # T_BC from the quaternion (w 0.8, z 0.6): a rotation about z by 2 atan2(0.6, 0.8).
    a = 2 * np.arctan2(0.6, 0.8)
    np.testing.assert_allclose(c.T_BC, [[np.cos(a), -np.sin(a), 0, 0.1],
                                        [np.sin(a), np.cos(a), 0, 0.2], [0, 0, 1, 0.3],
                                        [0, 0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("kw, match", [
    ({"gyro_x": float("nan")}, r"field '/imu0': message 2: NaN or inf in angular_velocity"),
    ({"gyro_x": float("inf")}, r"field '/imu0': message 2: NaN or inf"),
    ({"gyro_x": 1e5}, r"field '/imu0': message 2: w_x is 100000.0 rad/s, beyond the default "
     r"range \+-69.8132 rad/s"),
    ({"model": "rational_polynomial", "d": (0.1,) * 8},
     r"field '/cam0/camera_info.distortion_model': distortion model 'rational_polynomial' "
     r"not supported"),
    ({"d": (-0.28, 0.07, 2e-4, 2e-5, 0.01)},
     r"field '/cam0/camera_info.distortion_model': plumb_bob k3 = 0.01; only k3 = 0"),
    ({"model": "equidistant", "d": (0.1, 0.2)}, r"equidistant with 2 coefficients; expected 4"),
    ({"tf_parent": "base_link"}, r"field '/tf_static': camera frame 'cam0' is given relative "
     r"to 'base_link'; expected the IMU frame 'imu0'"),
])
def test_bad_bag_imu_and_camera(tmp_path: Path, kw: dict, match: str) -> None:
    _camera_bag(tmp_path / "bad", **kw)
    with pytest.raises(DataError, match=match):
        load_bag(tmp_path / "bad")


def test_bag_notes_name_the_real_flags(data_root):
    """`lbdu info` on a bag advises command-line flags, never Python argument names."""
    bags = sorted(data_root.rglob("*.bag"))
    assert bags, "the shared data holds one real ROS1 bag"
    notes = " ".join(load_bag(bags[0]).notes)
    assert "=" not in notes.replace("==", "")
    assert "noise: bags carry no noise densities" in notes
