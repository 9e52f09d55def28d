"""ROS bags (ROS1 ``.bag``; ROS2 folders, sqlite3 or mcap storage) through ``rosbags``.

Reading picks topics by message type:

- IMU: ``sensor_msgs/msg/Imu``;
- camera: ``sensor_msgs/msg/Image`` (stamps; pixels on request), else the stamps
  of ``sensor_msgs/msg/CameraInfo``;
- ground truth: ``geometry_msgs/msg/PoseStamped``, ``TransformStamped``,
  ``PointStamped`` (position only, e.g. EuRoC's Leica), ``tf2_msgs/msg/TFMessage``
  (one child frame), and ``nav_msgs/msg/Odometry`` only when the topic name
  looks like ground truth (odometry is usually an estimate, e.g. wheel odometry).

When several topics match, the one whose name looks like the role wins; if that
is still ambiguous, or nothing matches, a :class:`DataError` lists the
candidates and the keyword (``imu_topic=`` ...) that chooses.

Stamps are the messages' ``header.stamp`` (sensor time), not the bag's receive
time. A position-only ground truth (``PointStamped``) has NaN quaternions, so any
rotation metric on it is NaN, never silently zero.

Writing (:func:`write_bag`): ``sensor_msgs/Imu`` on ``/imu0``; ground truth as
``nav_msgs/Odometry`` on ``/groundtruth`` when velocity exists (twist in the body
frame, as ROS specifies), else ``geometry_msgs/PoseStamped``; every camera stamp as
``sensor_msgs/CameraInfo`` on ``/cam0/camera_info`` (with the intrinsics when
calibrated), images as ``sensor_msgs/Image`` mono8 on ``/cam0/image_raw`` where
they exist, and ``T_BC`` once on ``/tf_static`` (``imu0`` -> ``cam0``). Biases
and noise densities have no place in these messages and are not written.
"""

from __future__ import annotations

import re
import sqlite3
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from lbdu_gtsam import se3, so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.imu_checks import check_range, check_rate
from lbdu_gtsam.io.atomic import atomic_path
from lbdu_gtsam.types import (EUROC_NOISE, CameraCalib, GroundTruth, ImuNoise, ImuSamples, Sequence,
                              check_increasing)

IMU_TYPES = ("sensor_msgs/msg/Imu",)
IMAGE_TYPES = ("sensor_msgs/msg/Image",)
CAMINFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
GT_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped",
            "geometry_msgs/msg/PointStamped", "tf2_msgs/msg/TFMessage", "nav_msgs/msg/Odometry")
_GT_NAME = re.compile(r"ground_?truth|\bgt\b|vicon|leica|mocap|optitrack|qualisys", re.I)
_ROLE_NAME = {"imu": re.compile(r"imu", re.I), "image": re.compile(r"cam|image", re.I),
              "gt": _GT_NAME}
FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")
_IMU_FRAME, _CAM_FRAME, _WORLD_FRAME = "imu0", "cam0", "world"


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as R1Error
    from rosbags.rosbag2 import ReaderError as R2Error
    from rosbags.serde import SerdeError
    # Truncated files surface as any of these, depending on where the cut falls.
    return (AnyReaderError, R1Error, R2Error, SerdeError, struct.error, sqlite3.Error, EOFError,
            OSError, ValueError, KeyError, IndexError)


@contextmanager
def _open(path: Path) -> Iterator[Any]:
    from rosbags.highlevel import AnyReader
    if not path.exists():
        raise DataError(path, "not found (expected a ROS1 .bag file or a ROS2 bag folder)")
    errors = _reader_errors()
    try:
        reader = AnyReader([path])
        reader.open()
    except errors as e:
        raise DataError(path, f"cannot read as a ROS bag ({e.__class__.__name__}: {e}); "
                        "expected a complete ROS1 .bag or ROS2 bag folder") from None
    try:
        yield reader
    except errors as e:
        if isinstance(e, DataError):
            raise
        raise DataError(path, f"bag is damaged or truncated ({e.__class__.__name__}: {e})"
                        ) from None
    finally:
        try:
            reader.close()
        except errors:
            pass


def is_bag(path: str | Path) -> bool:
    """A ROS1 ``.bag`` file or a ROS2 bag folder (with ``metadata.yaml``)."""
    path = Path(path)
    return (path.is_file() and path.suffix == ".bag") or (path / "metadata.yaml").is_file()


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pick(reader: Any, types: tuple[str, ...], role: str, topic: str | None,
          path: Path, required: bool) -> Any | None:
    """The one connection for ``role``: by ``topic``, else by type and then by name."""
    cands = [c for c in reader.connections if c.msgtype in types]
    if role == "gt":  # odometry is only ground truth when named so; /tf_static is calibration
        cands = [c for c in cands if c.topic != "/tf_static" and (
            c.msgtype != "nav_msgs/msg/Odometry" or _GT_NAME.search(c.topic))]
    listing = ", ".join(f"{c.topic} ({c.msgtype})" for c in cands) or "none"
    if topic is not None:
        named = [c for c in reader.connections if c.topic == topic]
        if not named:
            raise DataError(path, f"no topic {topic!r} (candidates for {role}: {listing})",
                            field=f"{role}_topic")
        if named[0].msgtype not in types:
            raise DataError(path, f"topic {topic!r} is {named[0].msgtype}; expected one of "
                            f"{', '.join(types)}", field=f"{role}_topic")
        return named[0]
    topics = sorted({c.topic for c in cands})
    if len(topics) > 1:
        topics = [t for t in topics if _ROLE_NAME[role].search(t)] or topics
    if len(topics) == 1:
        return next(c for c in cands if c.topic == topics[0])
    if len(topics) > 1:
        raise DataError(path, f"several {role} topics: {listing}; choose one with {role}_topic=",
                        field=f"{role}_topic")
    if required:
        raise DataError(path, f"no {role} topic (expected a message of type "
                        f"{' or '.join(types)}); topics: "
                        + ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections))
    return None


def _messages(reader: Any, conn: Any) -> Iterator[Any]:
    """Messages of ``conn``'s topic, in bag order; a ROS1 topic may have one connection
    per publisher."""
    same = [c for c in reader.connections if c.topic == conn.topic and c.msgtype == conn.msgtype]
    for c, _, raw in reader.messages(connections=same):
        yield reader.deserialize(raw, c.msgtype)


def _read_imu(reader: Any, conn: Any, path: Path) -> tuple[ImuSamples, str]:
    """The IMU samples and the IMU frame (the first message's ``header.frame_id``)."""
    t, w, a, frame = [], [], [], ""
    for m in _messages(reader, conn):
        frame = frame or m.header.frame_id
        t.append(_stamp_ns(m.header.stamp))
        w.append((m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z))
        a.append((m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z))
    t_ns = np.asarray(t, dtype=np.int64)
    _check_stamps(t_ns, path, conn.topic)
    gyro = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    accel = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    bad = ~(np.isfinite(gyro).all(axis=1) & np.isfinite(accel).all(axis=1))
    if bad.any():
        raise DataError(path, f"message {int(np.argmax(bad))}: NaN or inf in angular_velocity or "
                        "linear_acceleration (expected finite numbers)", field=conn.topic)
    imu = ImuSamples(t_ns, gyro, accel)
    # Bags state no range or rate: the defaults.
    check_range(path, imu, field=conn.topic, item="message")
    check_rate(path, imu, field=conn.topic)
    return imu, frame


def _check_stamps(t_ns: np.ndarray, path: Path, topic: str) -> None:
    """At least 2 messages, header stamps strictly increasing."""
    if len(t_ns) < 2:
        raise DataError(path, f"{len(t_ns)} message(s); expected at least 2", field=topic)
    check_increasing(path, t_ns, field=topic, item="message")


def _pose_of(m: Any, msgtype: str) -> tuple[int, np.ndarray, np.ndarray, np.ndarray | None]:
    """(t_ns, p, q_wxyz, v_body or None) of one ground-truth message."""
    if msgtype == "geometry_msgs/msg/PointStamped":
        p, q, v = m.point, None, None
    elif msgtype == "geometry_msgs/msg/TransformStamped":
        p, q, v = m.transform.translation, m.transform.rotation, None
    elif msgtype == "nav_msgs/msg/Odometry":
        p, q, v = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist.linear
    else:
        p, q, v = m.pose.position, m.pose.orientation, None
    qa = np.full(4, np.nan) if q is None else np.array([q.w, q.x, q.y, q.z])
    va = None if v is None else np.array([v.x, v.y, v.z])
    return _stamp_ns(m.header.stamp), np.array([p.x, p.y, p.z]), qa, va


def _read_gt(reader: Any, conn: Any, path: Path, notes: list[str]) -> GroundTruth:
    rows = []
    for m in _messages(reader, conn):
        if conn.msgtype == "tf2_msgs/msg/TFMessage":
            rows += [_pose_of(tf, "geometry_msgs/msg/TransformStamped") + (tf.child_frame_id,)
                     for tf in m.transforms]
        else:
            rows.append(_pose_of(m, conn.msgtype) + (None,))
    children = {r[4] for r in rows}
    if len(children) > 1:
        raise DataError(path, f"TFMessage with several child frames {sorted(children)}; "
                        "expected one (choose a single-pose topic with --gt-topic)", field=conn.topic)
    t_ns = np.asarray([r[0] for r in rows], dtype=np.int64)
    _check_stamps(t_ns, path, conn.topic)
    p = np.stack([r[1] for r in rows])
    q = np.stack([r[2] for r in rows])
    if np.isnan(q).all():
        notes.append(f"ground truth {conn.topic}: position only ({conn.msgtype}); "
                     "orientation is NaN")
    else:
        q = so3.normalize_quat(q, path, field=conn.topic, item="message")
    v = None
    if rows[0][3] is not None:
        # ROS gives the odometry twist in the child (body) frame: v_W = R_WB v_B.
        v_B = np.stack([r[3] for r in rows])
        v = np.einsum("nij,nj->ni", so3.quat_to_matrix(q), v_B)
    return GroundTruth(t_ns, p, q, v)


def _decode_image(m: Any, path: Path, topic: str) -> np.ndarray:
    channels = {"mono8": (1, np.uint8), "8UC1": (1, np.uint8), "bgr8": (3, np.uint8),
                "rgb8": (3, np.uint8), "mono16": (1, np.uint16), "16UC1": (1, np.uint16)}
    if m.encoding not in channels:
        raise DataError(path, f"image encoding {m.encoding!r} not supported (expected one of "
                        f"{', '.join(channels)})", field=topic)
    ch, dtype = channels[m.encoding]
    dtype = np.dtype(dtype).newbyteorder(">" if m.is_bigendian else "<")
    buf = np.asarray(m.data, dtype=np.uint8).reshape(m.height, m.step)
    img = buf[:, :m.width * ch * dtype.itemsize].copy().view(dtype).astype(dtype.newbyteorder("="))
    img = img.reshape(m.height, m.width, ch)
    if m.encoding == "rgb8":
        img = img[..., ::-1]  # OpenCV order, BGR
    return img[..., 0] if ch == 1 else img


def iter_images(path: str | Path, *, image_topic: str | None = None
                ) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_ns, image)`` per ``sensor_msgs/Image``; arrays (H,W) or (H,W,3) BGR."""
    path = Path(path)
    with _open(path) as reader:
        conn = _pick(reader, IMAGE_TYPES, "image", image_topic, path, required=True)
        for m in _messages(reader, conn):
            yield _stamp_ns(m.header.stamp), _decode_image(m, path, conn.topic)


def _read_camera(reader: Any, path: Path, image_topic: str | None, image_dir: Path | None,
                 imu_frame: str, notes: list[str]) -> tuple[np.ndarray | None, list[Path] | None,
                                                            CameraCalib | None]:
    img_conn = _pick(reader, IMAGE_TYPES, "image", image_topic, path, required=False)
    info_conn = next((c for c in reader.connections if c.msgtype in CAMINFO_TYPES), None)
    calib = (_read_calib(reader, info_conn, path, imu_frame, notes) if info_conn is not None
             else None)
    if img_conn is None:
        if info_conn is None:
            return None, None, calib
        t = np.asarray([_stamp_ns(m.header.stamp) for m in _messages(reader, info_conn)],
                       dtype=np.int64)
        _check_stamps(t, path, info_conn.topic)
        return t, None, calib
    stamps, paths = [], []
    if image_dir is not None:
        import cv2
        image_dir.mkdir(parents=True, exist_ok=True)
    for m in _messages(reader, img_conn):
        t = _stamp_ns(m.header.stamp)
        stamps.append(t)
        if image_dir is not None:
            out = image_dir / f"{t}.png"
            cv2.imwrite(str(out), _decode_image(m, path, img_conn.topic))
            paths.append(out)
    t_ns = np.asarray(stamps, dtype=np.int64)
    _check_stamps(t_ns, path, img_conn.topic)
    if info_conn is not None:
        info_t = np.asarray([_stamp_ns(m.header.stamp) for m in _messages(reader, info_conn)],
                            dtype=np.int64)
        # Images may cover only the first frames (as written for V1_01): keep every frame.
        if len(info_t) > len(t_ns) and np.array_equal(info_t[:len(t_ns)], t_ns):
            notes.append(f"camera: {len(t_ns)} images of {len(info_t)} frames")
            t_ns = info_t
    return t_ns, (paths if image_dir is not None else None), calib


def _field(m: Any, name: str) -> Any:
    # ROS1 CameraInfo spells the matrices D, K; ROS2 d, k.
    return getattr(m, name) if hasattr(m, name) else getattr(m, name.upper())


def _read_calib(reader: Any, info_conn: Any, path: Path, imu_frame: str,
                notes: list[str]) -> CameraCalib | None:
    """Intrinsics from the first CameraInfo, ``T_BC`` from the ``/tf_static`` transform
    ``imu_frame`` -> camera frame; None (with a note) when either is absent."""
    m = next(_messages(reader, info_conn))
    K = np.asarray(_field(m, "k"), dtype=np.float64)
    if not np.any(K):
        return None
    cam_frame = m.header.frame_id
    T_BC = None
    for c in reader.connections:
        if c.msgtype == "tf2_msgs/msg/TFMessage" and c.topic == "/tf_static":
            for tf_msg in _messages(reader, c):
                for tf in tf_msg.transforms:
                    if tf.child_frame_id != cam_frame:
                        continue
                    if tf.header.frame_id != imu_frame:
                        raise DataError(path, f"camera frame {cam_frame!r} is given relative to "
                                        f"{tf.header.frame_id!r}; expected the IMU frame "
                                        f"{imu_frame!r} (T_BC, body = IMU)", field="/tf_static")
                    tr, q = tf.transform.translation, tf.transform.rotation
                    R = so3.quat_to_matrix(so3.normalize_quat(
                        np.array([[q.w, q.x, q.y, q.z]]), path, field="/tf_static")[0])
                    T_BC = se3.make_T(R, [tr.x, tr.y, tr.z])
    if T_BC is None:
        notes.append(f"{info_conn.topic}: intrinsics but no /tf_static camera pose; calib=None")
        return None
    model, D = _distortion(m, path, info_conn.topic)
    return CameraCalib(np.array([K[0], K[4], K[2], K[5]]), model, D, (int(m.width), int(m.height)),
                       T_BC)


def _distortion(m: Any, path: Path, topic: str) -> tuple[str, np.ndarray]:
    """ROS ``plumb_bob`` ([k1, k2, p1, p2, k3], k3 = 0) -> radtan, ``equidistant`` ([k1..k4])."""
    D = np.asarray(_field(m, "d"), dtype=np.float64)
    field = f"{topic}.distortion_model"
    if m.distortion_model == "equidistant":
        if len(D) != 4:
            raise DataError(path, f"equidistant with {len(D)} coefficients; expected 4",
                            field=field)
        return "equidistant", D
    if m.distortion_model == "plumb_bob":
        if len(D) not in (4, 5):
            raise DataError(path, f"plumb_bob with {len(D)} coefficients; expected 5 "
                            "(k1, k2, p1, p2, k3)", field=field)
        if len(D) == 5 and D[4] != 0.0:
            raise DataError(path, f"plumb_bob k3 = {float(D[4])!r}; only k3 = 0 is supported "
                            "(radial-tangential with k1, k2, p1, p2)", field=field)
        return "radtan", D[:4]
    raise DataError(path, f"distortion model {m.distortion_model!r} not supported (expected "
                    "'plumb_bob' with k3 = 0, or 'equidistant')", field=field)


def load_bag(path: str | Path, *, imu_topic: str | None = None, image_topic: str | None = None,
             gt_topic: str | None = None, noise: ImuNoise | None = None,
             image_dir: str | Path | None = None) -> Sequence:
    """Read a bag into a :class:`Sequence` (``dataset='bag'``).

    ``noise``: the IMU noise densities, which bags do not carry (default: the EuRoC
    table, with a note). ``image_dir``: decode the images there as PNG and fill
    ``image_paths``; otherwise only their stamps are read.
    """
    path = Path(path)
    notes: list[str] = []
    with _open(path) as reader:
        imu_conn = _pick(reader, IMU_TYPES, "imu", imu_topic, path, required=True)
        imu, imu_frame = _read_imu(reader, imu_conn, path)
        gt_conn = _pick(reader, GT_TYPES, "gt", gt_topic, path, required=False)
        gt = _read_gt(reader, gt_conn, path, notes) if gt_conn is not None else None
        if gt_conn is None:
            odom = [c.topic for c in reader.connections if c.msgtype == "nav_msgs/msg/Odometry"]
            notes.append("no ground truth" + (f" (odometry {', '.join(odom)} not taken as ground "
                                              "truth; choose it with --gt-topic)" if odom else ""))
        cam_t, image_paths, calib = _read_camera(
            reader, path, image_topic, Path(image_dir) if image_dir is not None else None,
            imu_frame, notes)
    notes.insert(0, f"imu: {imu_conn.topic}")
    if gt_conn is not None:
        notes.insert(1, f"ground truth: {gt_conn.topic} ({gt_conn.msgtype})")
    if noise is None:
        noise = EUROC_NOISE
        notes.append("noise: bags carry no noise densities; shown: the EuRoC table's")
    name = path.stem if path.is_file() else path.name
    return Sequence(name=name, path=path, imu=imu, noise=noise, gt=gt, cam_t_ns=cam_t,
                    image_paths=image_paths, calib=calib, dataset="bag", notes=notes,
                    imu_sensor=imu_conn.topic)


# ---- writing -------------------------------------------------------------------------------

class _MsgFactory:
    """Builds messages for one typestore (ROS1 headers carry ``seq``; CameraInfo names differ)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_typestore
        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # the Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))
        self.T = self.ts.types

    def serialize(self, msg: Any) -> bytes:
        if self.ros1:
            return self.ts.serialize_ros1(msg, msg.__msgtype__)
        return self.ts.serialize_cdr(msg, msg.__msgtype__)

    def header(self, t_ns: int, frame: str, seq: int = 0) -> Any:
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(t_ns) // 1_000_000_000,
                                                      nanosec=int(t_ns) % 1_000_000_000)
        kw = {"seq": seq} if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](**kw, stamp=stamp, frame_id=frame)

    def vec(self, v: np.ndarray) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, q_wxyz: np.ndarray) -> Any:
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q_wxyz[1]), y=float(q_wxyz[2]),
                                                      z=float(q_wxyz[3]), w=float(q_wxyz[0]))

    def pose(self, p: np.ndarray, q_wxyz: np.ndarray) -> Any:
        pt = self.T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))
        return self.T["geometry_msgs/msg/Pose"](position=pt, orientation=self.quat(q_wxyz))

    def imu(self, k: int, t: int, w: np.ndarray, a: np.ndarray) -> Any:
        zeros = np.zeros(9)  # all-zero covariance: "unknown" by the ROS convention
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(t, _IMU_FRAME, k), orientation=self.quat([1.0, 0, 0, 0]),
            orientation_covariance=np.r_[-1.0, np.zeros(8)],  # -1: no orientation estimate
            angular_velocity=self.vec(w), angular_velocity_covariance=zeros,
            linear_acceleration=self.vec(a), linear_acceleration_covariance=zeros)

    def image(self, k: int, t: int, img: np.ndarray, path: Path) -> Any:
        encodings = {(2, np.uint8): "mono8", (3, np.uint8): "bgr8", (2, np.uint16): "mono16"}
        enc = encodings.get((img.ndim, img.dtype.type))
        if enc is None:
            raise DataError(path, f"image of shape {img.shape} and type {img.dtype}; expected "
                            "8-bit grey or BGR, or 16-bit grey")
        data = np.ascontiguousarray(img).astype(img.dtype.newbyteorder("<")).view(np.uint8)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(t, _CAM_FRAME, k), height=img.shape[0], width=img.shape[1],
            encoding=enc, is_bigendian=0, step=data.size // img.shape[0], data=data.ravel())

    def camera_info(self, k: int, t: int, calib: CameraCalib | None) -> Any:
        w, h = calib.resolution if calib else (0, 0)
        K = calib.K.ravel() if calib else np.zeros(9)
        D = np.r_[calib.distortion, 0.0] if calib and calib.distortion_model == "radtan" else (
            calib.distortion.copy() if calib else np.zeros(0))
        model = {"radtan": "plumb_bob", "equidistant": "equidistant"}.get(
            calib.distortion_model if calib else "", "")
        P = np.c_[K.reshape(3, 3), np.zeros(3)].ravel()
        mats = {"d": D, "k": K, "r": np.eye(3).ravel(), "p": P}
        if self.ros1:
            mats = {n.upper(): v for n, v in mats.items()}
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                         width=0, do_rectify=False)
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(t, _CAM_FRAME, k), height=h, width=w, distortion_model=model,
            binning_x=0, binning_y=0, roi=roi, **mats)


def write_bag(seq: Sequence, out: str | Path, fmt: str = "ros1") -> Path:
    """Write ``seq`` as a bag; ``fmt`` in ``ros1`` (a ``.bag`` file), ``ros2-sqlite3``,
    ``ros2-mcap`` (a folder). ``out`` must not exist. Returns the written path.

    Written under a temporary name and renamed when complete: a failure (a full disk)
    leaves no partial bag."""
    if fmt not in FORMATS:
        raise DataError("fmt", f"unknown bag format {fmt!r} (expected {', '.join(FORMATS)})")
    out = Path(out)
    if out.exists():
        raise DataError(out, "already exists (the bag writers do not overwrite)")
    with atomic_path(out) as tmp:
        try:
            _write_bag(seq, tmp, fmt)
        except sqlite3.Error as e:  # the sqlite3 storage's full disk is not an OSError
            raise DataError(out, f"cannot write ({e}); nothing was written") from None
    return out


def _write_bag(seq: Sequence, out: Path, fmt: str) -> None:
    f = _MsgFactory(ros1=fmt == "ros1")
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer
        writer = Writer(out)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
        writer = Writer(out, version=9, storage_plugin=plugin)
    with writer:
        def conn(topic: str, msgtype: str) -> Any:
            return writer.add_connection(topic, msgtype, typestore=f.ts)

        c = conn("/imu0", "sensor_msgs/msg/Imu")
        for k, (t, w, a) in enumerate(zip(seq.imu.t_ns, seq.imu.gyro_radps, seq.imu.accel_mps2)):
            writer.write(c, int(t), f.serialize(f.imu(k, int(t), w, a)))
        if seq.gt is not None:
            _write_gt(writer, conn, f, seq.gt)
        if seq.cam_t_ns is not None:
            _write_camera(writer, conn, f, seq)


def _write_gt(writer: Any, conn: Any, f: _MsgFactory, gt: GroundTruth) -> None:
    if gt.v_WB is not None:
        c = conn("/groundtruth", "nav_msgs/msg/Odometry")
        # ROS: the odometry twist is in the child (body) frame, v_B = R_WB^T v_WB.
        v_B = np.einsum("nji,nj->ni", gt.R_WB, gt.v_WB)
        for k, t in enumerate(gt.t_ns):
            twist = f.T["geometry_msgs/msg/Twist"](linear=f.vec(v_B[k]), angular=f.vec(np.zeros(3)))
            msg = f.T["nav_msgs/msg/Odometry"](
                header=f.header(int(t), _WORLD_FRAME, k), child_frame_id=_IMU_FRAME,
                pose=f.T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=f.pose(gt.p_WB[k], gt.q_WB_wxyz[k]), covariance=np.zeros(36)),
                twist=f.T["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                                   covariance=np.zeros(36)))
            writer.write(c, int(t), f.serialize(msg))
    elif np.isnan(gt.q_WB_wxyz).all():  # position only, e.g. read from a PointStamped topic
        c = conn("/groundtruth", "geometry_msgs/msg/PointStamped")
        for k, t in enumerate(gt.t_ns):
            pt = f.T["geometry_msgs/msg/Point"](x=float(gt.p_WB[k, 0]), y=float(gt.p_WB[k, 1]),
                                                z=float(gt.p_WB[k, 2]))
            msg = f.T["geometry_msgs/msg/PointStamped"](header=f.header(int(t), _WORLD_FRAME, k),
                                                        point=pt)
            writer.write(c, int(t), f.serialize(msg))
    else:
        c = conn("/groundtruth", "geometry_msgs/msg/PoseStamped")
        for k, t in enumerate(gt.t_ns):
            msg = f.T["geometry_msgs/msg/PoseStamped"](header=f.header(int(t), _WORLD_FRAME, k),
                                                       pose=f.pose(gt.p_WB[k], gt.q_WB_wxyz[k]))
            writer.write(c, int(t), f.serialize(msg))


def _write_camera(writer: Any, conn: Any, f: _MsgFactory, seq: Sequence) -> None:
    calib = seq.calib
    if calib is not None:
        c = conn("/tf_static", "tf2_msgs/msg/TFMessage")
        tr = f.T["geometry_msgs/msg/Transform"](translation=f.vec(calib.T_BC[:3, 3]),
                                                rotation=f.quat(so3.quat_from_matrix(
                                                    calib.T_BC[:3, :3])))
        t0 = int(seq.cam_t_ns[0])
        tf = f.T["geometry_msgs/msg/TransformStamped"](header=f.header(t0, _IMU_FRAME),
                                                       child_frame_id=_CAM_FRAME, transform=tr)
        writer.write(c, t0, f.serialize(f.T["tf2_msgs/msg/TFMessage"](transforms=[tf])))
    c = conn("/cam0/camera_info", "sensor_msgs/msg/CameraInfo")
    for k, t in enumerate(seq.cam_t_ns):
        writer.write(c, int(t), f.serialize(f.camera_info(k, int(t), calib)))
    if seq.image_paths:
        import cv2
        c = conn("/cam0/image_raw", "sensor_msgs/msg/Image")
        for k, (t, p) in enumerate(zip(seq.cam_t_ns, seq.image_paths)):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DataError(p, "cannot decode image (expected a PNG/JPEG file)")
            writer.write(c, int(t), f.serialize(f.image(k, int(t), img, p)))
