"""``lbdu diagnose`` refuses unusable input with one line and exit status 2."""

import numpy as np

from lbdu_gtsam.cli import main


def write_imu_only(root):
    imu = root / "seq" / "mav0" / "imu0"
    imu.mkdir(parents=True)
    t = 10**18 + np.arange(400) * 5_000_000
    rows = [f"{k},0.0,0.0,0.0,0.0,0.0,9.81" for k in t]
    (imu / "data.csv").write_text("#timestamp [ns],wx,wy,wz,ax,ay,az\n" + "\n".join(rows) + "\n")
    return root / "seq"


def test_sequence_without_ground_truth_is_a_one_line_error(tmp_path, capsys):
    seq = write_imu_only(tmp_path)
    assert main(["diagnose", "--data", str(seq), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "ground truth" in err and str(seq) in err


def test_folder_that_is_not_a_model_directory_is_a_one_line_error(tmp_path, capsys):
    seq = write_imu_only(tmp_path)
    assert main(["diagnose", "--data", str(seq), "--model", str(tmp_path),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a model directory" in err
    assert main(["diagnose", "--data", str(seq), "--mode", "linear",
                 "--out", str(tmp_path / "out")]) == 2
    assert "needs --model" in capsys.readouterr().err


def test_second_ground_truth_must_be_another_file(tmp_path, capsys):
    seq = write_imu_only(tmp_path)
    gt = seq / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir()
    t = 10**18 + np.arange(400) * 5_000_000
    rows = [f"{k},0,0,0,1,0,0,0,0,0,0,0,0,0,0,0,0" for k in t]
    (gt / "data.csv").write_text("#t,px,py,pz,qw,qx,qy,qz,vx,vy,vz,bwx,bwy,bwz,bax,bay,baz\n"
                                 + "\n".join(rows) + "\n")
    for source, says in (("csv", "the ground truth the sequence was loaded with"),
                         ("tum", "not found")):
        out = tmp_path / f"out-{source}"
        assert main(["diagnose", "--data", str(seq), "--second-gt", source,
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and says in err, err
