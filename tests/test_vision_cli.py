"""``lbdu features``: end to end on the real V1_01 files."""

from __future__ import annotations

import numpy as np

from lbdu_gtsam.cli import main
from lbdu_gtsam.vision.store import load_tracks


def test_import_with_protocols(euroc_root, tmp_path, capsys):
    seq_dir = euroc_root / "V1_01_easy"
    out = tmp_path / "eq.npz"
    rc = main(["features", "import", "--eqvio", str(seq_dir / "feature_tracks_eqvio_30s.csv"),
               "--out", str(out), "--outage", "10:5", "--distortion", "paper"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "501 frames" in text and "tracks per frame" in text and "mean track length" in text
    tr = load_tracks(out)
    t = (tr.frame_t_ns - tr.frame_t_ns[0]) * 1e-9
    assert tr.num_frames == 501 and not np.any((t >= 10.0) & (t < 15.0))


def test_track_writes_csv(euroc_root, tmp_path, capsys):
    out = tmp_path / "klt.csv"
    assert main(["features", "track", "--data", str(euroc_root / "V1_01_easy"),
                 "--out", str(out)]) == 0
    assert "ms/frame" in capsys.readouterr().out
    assert load_tracks(out).num_frames == 95


def test_bad_option_is_one_line_error(euroc_root, tmp_path, capsys):
    rc = main(["features", "simulate", "--data", str(euroc_root / "V1_01_easy"), "--seed", "0",
               "--out", str(tmp_path / "x.npz"), "--outage", "ten:5"])
    assert rc == 2
    assert "error: --outage: expected START:DURATION" in capsys.readouterr().err
