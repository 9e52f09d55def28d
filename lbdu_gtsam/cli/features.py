"""``lbdu features``: make feature tracks (simulate, KLT-track, import) and save them, or
draw one frame of them (show)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lbdu_gtsam.cli.args import (add_camera_path, fraction, nonneg_float, nonneg_int,
                                 positive_int)
from lbdu_gtsam.errors import DataError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("features", help="make feature tracks (simulate, track images, import) "
                       "or draw one frame of them (show)")
    fsub = p.add_subparsers(dest="features_command", required=True)

    sim = fsub.add_parser("simulate", help="semi-synthetic tracks along a sequence's ground truth")
    sim.add_argument("--data", required=True, help="ASL sequence folder")
    sim.add_argument("--seed", type=nonneg_int, required=True,
                     help="random seed (map, tracker, noise)")
    sim.add_argument("--max-features", type=positive_int,
                     help="tracks kept per frame (default 150)")
    sim.add_argument("--pixel-sigma", type=nonneg_float, help="pixel noise std, px (default 1)")
    sim.add_argument("--outlier-fraction", type=fraction,
                     help="fraction of tracks that are persistently wrong (default 0.02)")
    add_camera_path(sim)
    sim.set_defaults(func=_simulate)

    trk = fsub.add_parser("track", help="KLT front end on the sequence's images")
    trk.add_argument("--data", required=True, help="ASL sequence folder with cam0/data/*.png")
    trk.set_defaults(func=_track)

    imp = fsub.add_parser("import", help="read an EqVIO feature-track CSV")
    imp.add_argument("--eqvio", required=True, help="the CSV (e.g. feature_tracks_eqvio_30s.csv)")
    imp.add_argument("--data", help="its sequence folder, for calibration and exact stamps "
                     "(default: the CSV's folder when it is one)")
    imp.set_defaults(func=_import)

    show = fsub.add_parser("show", help="draw one frame's tracks, with trails, over its image",
                           description="Draw the tracks of frame K of a track file (saved "
                           ".npz/.csv tracks or an EqVIO csv) with their positions in the "
                           "frames before, over the camera image when the sequence has it.")
    show.add_argument("file", type=Path, help="track file: .npz/.csv from `lbdu features`, or "
                      "an EqVIO csv")
    show.add_argument("--frame", type=int, required=True, metavar="K",
                      help="frame index in the file, from 0")
    show.add_argument("--out", type=Path, required=True, metavar="PNG", help="output image")
    show.add_argument("--data", type=Path, help="the sequence folder, for the image and the "
                      "camera (default: the file's folder when it is one)")
    show.add_argument("--trail", type=int, default=10, metavar="N",
                      help="frames of trail behind each track (default 10)")
    show.set_defaults(func=_show)

    for q in (sim, trk, imp):
        q.add_argument("--out", required=True, help="output file, .npz or .csv")
        q.add_argument("--outage", help="START:DURATION s from the sequence start, e.g. 50:10")
        q.add_argument("--distortion", help="'paper' (15 s, 5 s, every 15 s, 10 px) or "
                       "START:DURATION:PERIOD:MAX_PX")


def _protocol_args(args: argparse.Namespace):
    from lbdu_gtsam.vision.protocols import parse_distortion, parse_outage

    outage = parse_outage(args.outage) if args.outage else None
    ramp = parse_distortion(args.distortion) if args.distortion else None
    return outage, ramp


def _finish(args: argparse.Namespace, tracks, calib, t0_ns: int, outage, ramp_on_tracks) -> int:
    from lbdu_gtsam.vision.protocols import apply_protocols
    from lbdu_gtsam.vision.store import save_tracks

    tracks = apply_protocols(tracks, calib, t0_ns, outage=outage, distortion=ramp_on_tracks)
    save_tracks(args.out, tracks)
    s = tracks.summary()
    print(f"{args.out}: {s['frames']} frames, {s['observations']} observations, "
          f"{s['tracks']} tracks; tracks per frame {s['tracks_per_frame_mean']:.1f} "
          f"(min {s['tracks_per_frame_min']}, max {s['tracks_per_frame_max']}); "
          f"mean track length {s['mean_track_length']:.1f} frames")
    if outage:
        print(f"outage: frames in [{outage[0]:g}, {outage[0] + outage[1]:g}) s dropped")
    if args.distortion:
        print(f"distortion: {args.distortion} shift ramp applied")
    return 0


def _load(path: str):
    from lbdu_gtsam.io.asl import load_sequence

    return load_sequence(path)


def _simulate(args: argparse.Namespace) -> int:
    from lbdu_gtsam.io.asl import require_calib
    from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks

    outage, ramp = _protocol_args(args)  # bad options fail before the work
    seq = _load(args.data)
    calib = require_calib(seq, "lbdu features simulate")
    if seq.gt is None:
        raise DataError(seq.path, "lbdu features simulate needs ground truth")
    given = {"max_features": args.max_features, "pixel_sigma_px": args.pixel_sigma,
             "outlier_fraction": args.outlier_fraction, "camera_path": args.camera_path}
    cfg = SynthConfig(**{k: v for k, v in given.items() if v is not None})
    tracks = simulate_tracks(seq, seed=args.seed, config=cfg)
    return _finish(args, tracks, calib, seq.t0_ns, outage, ramp)


def _track(args: argparse.Namespace) -> int:
    import numpy as np

    from lbdu_gtsam.io.asl import require_calib
    from lbdu_gtsam.vision.klt import KltTracker

    outage, ramp = _protocol_args(args)
    seq = _load(args.data)
    calib = require_calib(seq, "lbdu features track")
    if not seq.image_paths:
        raise DataError(seq.path, "no images (expected mav0/cam0/data.csv and cam0/data/*.png)")
    n = len(seq.image_paths)
    # The ramp shifts the images before tracking, so it is not applied to the tracks again.
    tracker = KltTracker(calib, distortion=ramp, t0_ns=seq.t0_ns)
    tracks = tracker.run(seq.image_paths, seq.cam_t_ns[:n])
    print(f"KLT: {n} images, {1e3 * np.mean(tracker.frame_time_s):.2f} ms/frame front end "
          f"(+{1e3 * np.mean(tracker.read_time_s):.2f} ms/frame reading)")
    return _finish(args, tracks, calib, seq.t0_ns, outage, None)


def _import(args: argparse.Namespace) -> int:
    from lbdu_gtsam.io.asl import is_sequence_dir
    from lbdu_gtsam.vision.eqvio import read_eqvio_tracks

    outage, ramp = _protocol_args(args)
    csv_path = Path(args.eqvio)
    seq_dir = args.data or (csv_path.parent if is_sequence_dir(csv_path.parent) else None)
    seq = _load(seq_dir) if seq_dir else None
    calib = seq.calib if seq else None
    if ramp is not None and calib is None:
        raise DataError(csv_path, "--distortion needs the camera model; pass --data SEQ")
    tracks, meta = read_eqvio_tracks(csv_path, calib=calib,
                                     cam_t_ns=seq.cam_t_ns if seq else None)
    if seq is None:
        print("no sequence folder: stamps rounded from t_abs, uv_px from the meta pinhole "
              "intrinsics without distortion, protocol times from the first frame")
    print(f"uv_px: {meta['uv_px_model']}; {meta['uv_px_outside_image']} observations "
          f"outside the image (kept)")
    t0_ns = seq.t0_ns if seq else int(tracks.frame_t_ns[0])
    return _finish(args, tracks, calib, t0_ns, outage, ramp)


def _show(args: argparse.Namespace) -> int:
    import numpy as np

    from lbdu_gtsam.io.asl import is_sequence_dir
    from lbdu_gtsam.vision.show import frame_figure, frame_tracks, image_at

    if args.out.suffix.lower() != ".png":
        raise DataError("--out", f"expected a .png file name, got {str(args.out)!r}")
    path = args.file
    if not path.is_file():
        raise DataError(path, "file not found (expected saved tracks .npz/.csv or an EqVIO csv)")
    seq_dir = args.data or (path.parent if is_sequence_dir(path.parent) else None)
    seq = _load(seq_dir) if seq_dir else None
    tracks = _read_any_tracks(path, seq)
    ft = frame_tracks(tracks, args.frame, args.trail, path)
    image = image_at(seq.image_paths, seq.cam_t_ns, ft.t_ns) if seq and seq.image_paths else None
    if seq is not None and seq.calib is not None:
        size = tuple(int(x) for x in seq.calib.resolution)
    else:  # no camera model: a canvas just holding every pixel of the file
        size = tuple(int(np.ceil(x)) + 1 for x in tracks.uv_px.max(axis=0)) if tracks.num_obs \
            else (640, 480)
    t_s = (ft.t_ns - (seq.t0_ns if seq else int(tracks.frame_t_ns[0]))) * 1e-9
    title = (f"{path.name}: frame {ft.frame}, {t_s:.2f} s from the start\n"
             f"{len(ft.track_ids)} tracks, trails of up to {args.trail} frames; "
             + ("over its camera image" if image is not None else "no image of this frame"))
    from lbdu_gtsam.io.atomic import atomic_path

    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        frame_figure(ft, image, size, title).savefig(tmp)
    print(f"{args.out}: {title.replace(chr(10), '; ')}")
    return 0


def _read_any_tracks(path: Path, seq):
    """Saved tracks or an EqVIO csv (told apart by its first column, ``row_type``)."""
    from lbdu_gtsam.vision.eqvio import is_eqvio_csv, read_eqvio_tracks
    from lbdu_gtsam.vision.store import load_tracks

    if not is_eqvio_csv(path):
        return load_tracks(path)
    return read_eqvio_tracks(path, calib=seq.calib if seq else None,
                             cam_t_ns=seq.cam_t_ns if seq else None)[0]
