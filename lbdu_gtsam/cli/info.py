"""``lbdu info PATH``: what a sequence, dataset root or bag holds, and its gaps."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import Sequence, median_rate_hz

GT_NOTE = "ground truth: "


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarize a sequence, dataset root or bag",
                       description="Duration, IMU rate and gaps, ground-truth source, rate, "
                       "coverage and gaps, camera frames and images, calibration and noise. "
                       "A folder that is not a sequence is searched for sequences and bags.")
    p.add_argument("path", help="ASL sequence folder, dataset root, ROS1 .bag or ROS2 bag folder")
    add_source_args(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def add_source_args(p: argparse.ArgumentParser) -> None:
    """Options choosing what to read: ASL ground truth, bag topics."""
    p.add_argument("--gt", default="auto", choices=["auto", "csv", "tum", "mocap", "none"],
                   help="ASL ground truth: first found (auto), or which file (default: auto)")
    p.add_argument("--imu-topic", help="bag: the IMU topic when several (sensor_msgs/Imu)")
    p.add_argument("--image-topic", help="bag: the camera topic when several")
    p.add_argument("--gt-topic", help="bag: the ground-truth topic (pose, point or odometry)")


def _rate_hz(t_ns: np.ndarray) -> float | None:
    """:func:`median_rate_hz`, None (JSON null) below 2 stamps."""
    return median_rate_hz(t_ns) if len(t_ns) > 1 else None


def summarize(seq: Sequence) -> dict[str, Any]:
    """Plain-JSON facts about ``seq``; durations in s, rates in Hz."""
    imu_dt = np.diff(seq.imu.t_ns)
    k = int(np.argmax(imu_dt))
    out: dict[str, Any] = {
        "name": seq.name, "path": str(seq.path), "dataset": seq.dataset,
        "duration_s": seq.duration_s,
        "imu": {"samples": len(seq.imu), "rate_hz": _rate_hz(seq.imu.t_ns),
                "max_dt_s": float(imu_dt[k]) * 1e-9,
                "max_dt_at_s": float(seq.imu.t_ns[k] - seq.t0_ns) * 1e-9},
        "gt": None, "camera": None, "calib": None,
        "noise": {"gyro_noise": seq.noise.gyro_noise, "accel_noise": seq.noise.accel_noise,
                  "gyro_walk": seq.noise.gyro_walk, "accel_walk": seq.noise.accel_walk},
        "notes": list(seq.notes),
    }
    gt = seq.gt
    if gt is not None:
        gdt = np.diff(gt.t_ns) if len(gt) > 1 else np.zeros(1, dtype=np.int64)
        j = int(np.argmax(gdt))
        gaps = gt.gaps()
        out["gt"] = {
            "source": next((n[len(GT_NOTE):] for n in seq.notes if n.startswith(GT_NOTE)), None),
            "samples": len(gt), "rate_hz": _rate_hz(gt.t_ns),
            "start_s": float(gt.t_ns[0] - seq.t0_ns) * 1e-9,
            "end_s": float(gt.t_ns[-1] - seq.t0_ns) * 1e-9,
            # Share of IMU samples at which the ground truth can be interpolated.
            "coverage_pct": 100.0 * float(np.mean(gt.covered(seq.imu.t_ns))),
            "max_gap_s": float(gdt[j]) * 1e-9,
            "max_gap_at_s": float(gt.t_ns[j] - seq.t0_ns) * 1e-9,
            "gaps": len(gaps), "gap_threshold_s": gt.max_interp_gap_s,
            "velocity": gt.v_WB is not None, "biases": gt.b_g is not None,
            "orientation": not bool(np.isnan(gt.q_WB_wxyz).all()),
            "jitter": _jitter(seq),
        }
    if seq.cam_t_ns is not None:
        out["camera"] = {"frames": len(seq.cam_t_ns), "rate_hz": _rate_hz(seq.cam_t_ns),
                         "images": len(seq.image_paths) if seq.image_paths else 0}
    c = seq.calib
    if c is not None:
        out["calib"] = {"model": "pinhole", "distortion": c.distortion_model,
                        "resolution": list(c.resolution), "intrinsics": c.intrinsics.tolist(),
                        "distortion_coeffs": c.distortion.tolist(), "T_BC": c.T_BC.tolist(),
                        "rate_hz": c.rate_hz}
    return out


def _jitter(seq: Sequence) -> dict[str, Any] | None:
    """The ground truth against the gyro (:func:`~lbdu_gtsam.vision.camera_path.reference_jitter`);
    None without an orientation or an IMU over it."""
    from dataclasses import asdict

    from lbdu_gtsam.vision.camera_path import reference_jitter

    gt = seq.gt
    if len(gt) < 3 or np.isnan(gt.q_WB_wxyz).any() or len(seq.imu) < 2:
        return None
    j = reference_jitter(gt, seq.imu)
    return None if j is None else asdict(j)


def load_any(path: Path, args: argparse.Namespace | None = None) -> Sequence:
    """An ASL sequence folder or a bag, with the choices of :func:`add_source_args`."""
    from lbdu_gtsam.io.asl import is_sequence_dir, load_sequence
    from lbdu_gtsam.io.rosbag import is_bag, load_bag
    if is_bag(path):
        return load_bag(path, imu_topic=getattr(args, "imu_topic", None),
                        image_topic=getattr(args, "image_topic", None),
                        gt_topic=getattr(args, "gt_topic", None))
    if is_sequence_dir(path):
        return load_sequence(path, gt=getattr(args, "gt", "auto"))
    raise DataError(path, "not an ASL sequence folder (mav0/imu0/) or a ROS bag "
                    "(.bag file, or folder with metadata.yaml)")


def find_inputs(path: Path) -> list[Path]:
    """``path`` itself if it is a sequence or bag, else every one below it."""
    from lbdu_gtsam.io.asl import find_sequences, is_sequence_dir
    from lbdu_gtsam.io.rosbag import is_bag
    if not path.exists():
        raise DataError(path, "not found (expected an ASL sequence folder, dataset root or bag)")
    if is_bag(path) or is_sequence_dir(path) or path.is_file():
        return [path]
    bags = [p for p in path.rglob("*.bag") if p.is_file()]
    bags += [p.parent for p in path.rglob("metadata.yaml")]
    found = find_sequences(path) + sorted(bags)
    if not found:
        raise DataError(path, "no ASL sequence (mav0/imu0/) or ROS bag found below this folder")
    return found


def _fmt(s: dict[str, Any]) -> str:
    imu = s["imu"]
    lines = [f"{s['name']}  ({s['dataset']}, {s['path']})",
             f"  duration   {s['duration_s']:.2f} s",
             f"  imu        {imu['samples']} samples at {imu['rate_hz']:.1f} Hz, largest dt "
             f"{imu['max_dt_s'] * 1e3:.1f} ms (at {imu['max_dt_at_s']:.2f} s)"]
    g = s["gt"]
    if g is None:
        lines.append("  gt         none")
    else:
        kind = "pose+velocity+biases" if g["biases"] else (
            "pose+velocity" if g["velocity"] else "pose" if g["orientation"] else "position only")
        lines.append(f"  gt         {g['source']}: {g['samples']} {kind} at {g['rate_hz']:.1f} Hz, "
                     f"covers {g['coverage_pct']:.1f}% of IMU samples")
        lines.append(f"             {g['gaps']} gaps > {g['gap_threshold_s'] * 1e3:.0f} ms, "
                     f"largest {g['max_gap_s']:.3f} s (at {g['max_gap_at_s']:.2f} s)")
        j = g["jitter"]
        if j is not None:
            share = (lambda x: "-" if x is None else f"{100 * x:.1f} %")
            lines.append(f"             attitude vs gyro over {j['window_s']:g} s: median "
                         f"{j['attitude_median_deg']:.3f} deg, p99 {j['attitude_p99_deg']:.3f} "
                         f"deg; > 1 deg {share(j['over_1deg_near_gap'])} within 0.5 s of a "
                         f"gap, {share(j['over_1deg_far_from_gap'])} beyond 2 s")
            rms = ", ".join(f"{x:.2f}" for x in j["position_rms_mm"])
            lines.append(f"             position jitter about a cubic fit: {rms} mm rms")
    cam = s["camera"]
    lines.append("  camera     none" if cam is None else
                 f"  camera     {cam['frames']} frames at {cam['rate_hz']:.2f} Hz, "
                 f"{cam['images']} images present")
    c = s["calib"]
    lines.append("  calib      none" if c is None else
                 f"  calib      {c['model']} {c['distortion']} {c['resolution'][0]}x"
                 f"{c['resolution'][1]}, f = {c['intrinsics'][0]:.1f}, {c['intrinsics'][1]:.1f} px")
    n = s["noise"]
    lines.append(f"  noise      gyro {n['gyro_noise']:.3g} rad/s/rtHz, accel {n['accel_noise']:.3g}"
                 f" m/s^2/rtHz, gyro walk {n['gyro_walk']:.3g}, accel walk {n['accel_walk']:.3g}")
    lines += [f"  note       {x}" for x in s["notes"] if not x.startswith(GT_NOTE)]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    summaries = [summarize(load_any(p, args)) for p in find_inputs(Path(args.path))]
    if args.json:
        print(json.dumps({"sequences": summaries}, indent=2))
    else:
        print("\n\n".join(_fmt(s) for s in summaries))
    return 0
