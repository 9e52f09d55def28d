"""``lbdu convert SEQ --to FMT --out PATH``: an ASL sequence (or a bag) to a ROS bag."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from lbdu_gtsam.cli.args import nonneg_float, positive_float
from lbdu_gtsam.cli.info import add_source_args
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import GroundTruth, Sequence

TARGETS = {"ros1": "ros1", "ros2": "ros2-sqlite3", "ros2-mcap": "ros2-mcap"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="write a sequence as a ROS1 or ROS2 bag",
                       description="IMU on /imu0, ground truth on /groundtruth, camera stamps "
                       "on /cam0/camera_info, images (where present) on /cam0/image_raw.")
    p.add_argument("seq", help="ASL sequence folder or ROS bag")
    p.add_argument("--to", choices=sorted(TARGETS), required=True,
                   help="ros1 (.bag file), ros2 (sqlite3 folder) or ros2-mcap (folder)")
    p.add_argument("--out", required=True, help="output path (must not exist; written under "
                   "a temporary name and renamed when complete)")
    p.add_argument("--start", type=nonneg_float, default=0.0,
                   help="start, s after the first IMU sample (default: 0)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="length in s (default: to the end)")
    add_source_args(p)
    p.set_defaults(func=run)


def time_slice(seq: Sequence, start_s: float = 0.0, duration_s: float | None = None) -> Sequence:
    """The part of ``seq`` in ``[t0 + start, t0 + start + duration)``, t0 the first IMU stamp.

    Images stay aligned with the first camera stamps (``image_paths[i]`` at ``cam_t_ns[i]``).
    """
    if not start_s >= 0:
        raise DataError("--start", f"must be >= 0 s, got {start_s}")
    if duration_s is not None and not duration_s > 0:
        raise DataError("--duration", f"must be > 0 s, got {duration_s}")
    t_a = seq.t0_ns + int(round(start_s * 1e9))
    t_b = None if duration_s is None else t_a + int(round(duration_s * 1e9))

    def window(t_ns: np.ndarray) -> tuple[int, int]:
        i0 = int(np.searchsorted(t_ns, t_a, side="left"))
        i1 = len(t_ns) if t_b is None else int(np.searchsorted(t_ns, t_b, side="left"))
        return i0, i1

    i0, i1 = window(seq.imu.t_ns)
    if i1 - i0 < 2:
        end = "the end" if duration_s is None else f"{start_s + duration_s:g} s"
        raise DataError(seq.path, f"the window from {start_s:g} s to {end} holds "
                        f"{max(i1 - i0, 0)} IMU samples, expected at least 2 (the sequence "
                        f"lasts {seq.duration_s:.2f} s)")
    gt = seq.gt
    if gt is not None:
        g0, g1 = window(gt.t_ns)

        def cut(x: np.ndarray | None) -> np.ndarray | None:
            return None if x is None else x[g0:g1]

        gt = GroundTruth(gt.t_ns[g0:g1], gt.p_WB[g0:g1], gt.q_WB_wxyz[g0:g1], cut(gt.v_WB),
                         cut(gt.b_g), cut(gt.b_a), gt.gap_threshold_s) if g1 > g0 else None
    cam_t, images = seq.cam_t_ns, seq.image_paths
    if cam_t is not None:
        c0, c1 = window(cam_t)
        cam_t = cam_t[c0:c1]
        if images is not None:
            images = images[c0:min(c1, len(images))] or None
    notes = seq.notes + [f"time slice: {start_s:g} s + "
                         f"{'rest' if duration_s is None else f'{duration_s:g} s'}"]
    return dataclasses.replace(seq, imu=seq.imu.slice(i0, i1), gt=gt, cam_t_ns=cam_t,
                               image_paths=images, notes=notes)


def run(args: argparse.Namespace) -> int:
    from lbdu_gtsam.cli.info import load_any
    from lbdu_gtsam.io.rosbag import write_bag

    seq = load_any(Path(args.seq), args)
    if args.start or args.duration is not None:
        seq = time_slice(seq, args.start, args.duration)
    out = write_bag(seq, args.out, TARGETS[args.to])
    n_img = len(seq.image_paths) if seq.image_paths else 0
    print(f"wrote {out} ({args.to}): {len(seq.imu)} IMU, "
          f"{len(seq.gt) if seq.gt is not None else 0} ground truth, "
          f"{len(seq.cam_t_ns) if seq.cam_t_ns is not None else 0} camera stamps, {n_img} images")
    return 0
