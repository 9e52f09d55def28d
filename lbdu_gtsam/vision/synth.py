"""Semi-synthetic feature tracks: real trajectory, real camera, simulated scene.

The camera follows the ground truth at the sequence's real image stamps,
``T_WC(t) = T_WB(t) T_BC`` (as recorded, or smoothed: ``SynthConfig.camera_path``,
:mod:`lbdu_gtsam.vision.camera_path`), and sees a static map of points on the walls, floor
and ceiling of a box a few metres larger than the trajectory (seen from inside a
convex box, no point hides another). A KLT-like tracker keeps up to
``max_features`` tracks: a track lives while its point is in front of the camera,
inside the image with a border and within a depth range, and dies at random with
a mean life; lost tracks are replaced by new visible points spread over an image
grid. Pixel noise, persistent outliers and optional per-feature time jitter are
added last, and ``xy_norm`` is the undistortion of the noisy pixel.

Frames whose stamp has no ground truth (outside it, or inside a gap) are left
out, and every track ends at such a gap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam import se3, so3
from lbdu_gtsam.choices import CameraPath
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import CameraCalib, GroundTruth, Sequence, median_rate_hz
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.camera_path import smoothed_ground_truth
from lbdu_gtsam.vision.tracks import FeatureTracks


@dataclass(frozen=True)
class SynthConfig:
    """Scene, tracker and noise settings (m, px, s).

    Outliers: a fraction of new tracks is wrong for good; half of them carry a
    constant pixel offset (magnitude uniform in ``outlier_offset_px``), half jump
    after 2-19 frames to another landmark ``outlier_jump_px`` away in the image and
    follow it from then on (the association error real trackers make).
    """

    max_features: int = 150
    landmark_density_per_m2: float = 20.0
    box_margin_m: float = 2.5        # walls this far beyond the trajectory, horizontally
    box_margin_z_m: float = 1.5      # floor and ceiling this far below/above it
    relief_m: float = 0.3            # points lie up to this far off their wall, inwards
    border_px: float = 10.0
    min_depth_m: float = 0.3
    max_depth_m: float = 15.0
    mean_track_life_s: float = 3.0   # random loss, exponential life
    grid: tuple[int, int] = (8, 6)   # detection cells across, down
    min_spacing_px: float = 15.0
    pixel_sigma_px: float = 1.0
    outlier_fraction: float = 0.02
    outlier_offset_px: tuple[float, float] = (5.0, 30.0)
    outlier_jump_px: tuple[float, float] = (20.0, 150.0)
    time_jitter_s: float = 0.0       # std of per-observation timing error (off)
    camera_path: CameraPath = CameraPath.GROUND_TRUTH

    def __post_init__(self) -> None:
        checks = {"max_features": self.max_features >= 1,
                  "landmark_density_per_m2": self.landmark_density_per_m2 > 0,
                  "min_depth_m": 0 <= self.min_depth_m < self.max_depth_m,
                  "mean_track_life_s": self.mean_track_life_s > 0,
                  "pixel_sigma_px": self.pixel_sigma_px >= 0,
                  "outlier_fraction": 0 <= self.outlier_fraction <= 1,
                  "time_jitter_s": self.time_jitter_s >= 0}
        for name, ok in checks.items():
            if not ok:
                raise DataError("SynthConfig", f"invalid value {getattr(self, name)!r}",
                                field=name)
        object.__setattr__(self, "camera_path",
                           CameraPath.parse(self.camera_path, "SynthConfig", "camera_path"))


@dataclass
class SynthResult:
    """Tracks plus the truth behind them: ``points_W`` (L,3) m, the landmark each
    observation shows ``obs_landmark`` (M,), and the camera poses ``T_WC`` (F,4,4)."""

    tracks: FeatureTracks
    points_W: np.ndarray
    obs_landmark: np.ndarray
    T_WC: np.ndarray


def simulate_tracks(seq: Sequence, *, seed: int,
                    config: SynthConfig | None = None) -> FeatureTracks:
    """Semi-synthetic tracks for ``seq`` (needs ``gt``, ``cam_t_ns``, ``calib``)."""
    return simulate(seq, seed=seed, config=config).tracks


def simulate(seq: Sequence, *, seed: int, config: SynthConfig | None = None) -> SynthResult:
    """As :func:`simulate_tracks`, also returning the map and poses used."""
    cfg = config or SynthConfig()
    for name in ("gt", "cam_t_ns", "calib"):
        if getattr(seq, name) is None:
            raise DataError(seq.path, f"semi-synthetic tracks need the sequence's {name}",
                            field=name)
    calib, gt = seq.calib, seq.gt
    if cfg.camera_path == CameraPath.SMOOTHED:
        gt = smoothed_ground_truth(gt, seq.imu)
    rng = np.random.default_rng(seed)

    t_ns = np.asarray(seq.cam_t_ns, dtype=np.int64)
    T_WC_all = camera_poses(gt, calib, t_ns)
    valid = np.isfinite(T_WC_all[:, 0, 0])
    if not np.any(valid):
        raise DataError(seq.path, "no camera stamp lies inside the ground truth")
    t_ns, T_WC = t_ns[valid], T_WC_all[valid]
    # A frame follows a skipped one: tracks cannot cross the skipped stretch.
    after_gap = np.zeros(len(t_ns), dtype=bool)
    after_gap[1:] = np.diff(np.nonzero(valid)[0]) > 1

    points_W = box_landmarks(T_WC[:, :3, 3], cfg, rng)
    rate_hz = median_rate_hz(t_ns) if len(t_ns) > 1 else 20.0
    tracker = _Tracker(calib, cfg, rng, rate_hz)
    rows = [tracker.step(k, T_WC[k], points_W, reset=bool(after_gap[k]))
            for k in range(len(t_ns))]

    frame = np.concatenate([np.full(len(r[0]), k, dtype=np.int64) for k, r in enumerate(rows)])
    track = np.concatenate([r[0] for r in rows]).astype(np.int64)
    landmark = np.concatenate([r[1] for r in rows]).astype(np.int64)
    uv_true = np.concatenate([r[2] for r in rows]).reshape(-1, 2)
    offset = np.concatenate([r[3] for r in rows]).reshape(-1, 2)
    outlier = np.concatenate([r[4] for r in rows]).astype(bool)

    if cfg.time_jitter_s > 0:
        uv_true = _jittered_pixels(gt, calib, t_ns[frame], points_W[landmark], uv_true,
                                   cfg.time_jitter_s, rng)
    uv = uv_true + offset + rng.normal(0.0, cfg.pixel_sigma_px, uv_true.shape)
    xy = camera.undistort(calib, uv)
    keep = camera.in_image(calib, uv) & np.isfinite(xy).all(axis=1)
    tracks = FeatureTracks(t_ns, frame[keep], track[keep], uv[keep], xy[keep], outlier[keep])
    return SynthResult(tracks, points_W, landmark[keep], T_WC)


def camera_poses(gt: GroundTruth, calib: CameraCalib, t_ns: np.ndarray) -> np.ndarray:
    """``T_WC = T_WB(t) T_BC`` (N,4,4) at ``t_ns``; NaN where the ground truth has no pose."""
    # Queries in any order, repeats allowed: interpolate once per distinct stamp.
    t_u, inv = np.unique(np.asarray(t_ns, dtype=np.int64), return_inverse=True)
    g = gt.interpolate(t_u, strict=False)
    T_WB = np.full((len(t_u), 4, 4), np.nan)
    ok = np.isfinite(g.q_WB_wxyz).all(axis=1)
    T_WB[ok] = se3.make_T(so3.quat_to_matrix(g.q_WB_wxyz[ok]), g.p_WB[ok])
    return (T_WB @ calib.T_BC)[inv.ravel()]


def box_landmarks(p_W: np.ndarray, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """Points (L,3) on the six faces of the trajectory's bounding box grown by the margins,
    each moved inwards by up to ``relief_m`` so the scene is not six exact planes."""
    margin = np.array([cfg.box_margin_m, cfg.box_margin_m, cfg.box_margin_z_m])
    lo, hi = p_W.min(axis=0) - margin, p_W.max(axis=0) + margin
    size = hi - lo
    points = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        n = rng.poisson(cfg.landmark_density_per_m2 * size[u] * size[v])
        for wall, inward in ((lo[axis], 1.0), (hi[axis], -1.0)):
            P = np.empty((n, 3))
            P[:, u] = rng.uniform(lo[u], hi[u], n)
            P[:, v] = rng.uniform(lo[v], hi[v], n)
            P[:, axis] = wall + inward * rng.uniform(0.0, cfg.relief_m, n)
            points.append(P)
    return np.concatenate(points)


class _Tracker:
    """Per-frame track bookkeeping; ``step`` returns this frame's
    (track ids, landmarks, true pixels, outlier offsets, outlier flags)."""

    def __init__(self, calib: CameraCalib, cfg: SynthConfig, rng: np.random.Generator,
                 rate_hz: float) -> None:
        self.calib, self.cfg, self.rng = calib, cfg, rng
        self.mean_life_frames = cfg.mean_track_life_s * rate_hz
        self.next_id = 0
        self.id = np.zeros(0, dtype=np.int64)
        self.lm = np.zeros(0, dtype=np.int64)
        self.death = np.zeros(0, dtype=np.int64)     # first frame the track is gone
        self.offset = np.zeros((0, 2))
        self.switch = np.zeros(0, dtype=np.int64)    # frame of the wrong-landmark jump, -1 none
        self.bad = np.zeros(0, dtype=bool)           # already wrong (offset, or jumped)

    def step(self, k: int, T_WC: np.ndarray, points_W: np.ndarray, *, reset: bool):
        cfg = self.cfg
        R_CW = T_WC[:3, :3].T
        X_C = (points_W - T_WC[:3, 3]) @ R_CW.T
        uv = camera.project(self.calib, X_C)
        visible = ((X_C[:, 2] > cfg.min_depth_m) & (X_C[:, 2] < cfg.max_depth_m)
                   & camera.in_image(self.calib, uv, cfg.border_px))

        alive = np.full(len(self.id), not reset) & visible[self.lm] & (self.death > k)
        self._keep(alive)
        self._jump(k, uv, visible)
        alive = visible[self.lm]
        alive &= camera.in_image(self.calib, uv[self.lm] + self.offset)
        self._keep(alive)
        if len(self.id) < cfg.max_features:
            self._detect(k, uv, visible)
        return self.id.copy(), self.lm.copy(), uv[self.lm], self.offset.copy(), self.bad.copy()

    def _keep(self, m: np.ndarray) -> None:
        for name in ("id", "lm", "death", "offset", "switch", "bad"):
            setattr(self, name, getattr(self, name)[m])

    def _jump(self, k: int, uv: np.ndarray, visible: np.ndarray) -> None:
        """Wrong-landmark outliers switch to another visible, untracked landmark whose
        pixel is ``outlier_jump_px`` away (the nearest one beyond the range's start if none is
        inside the range)."""
        lo, hi = self.cfg.outlier_jump_px
        for i in np.nonzero(self.switch == k)[0]:
            free = visible.copy()
            free[self.lm] = False
            cand = np.nonzero(free)[0]
            d = np.linalg.norm(uv[cand] - uv[self.lm[i]], axis=1)
            cand, d = cand[d >= lo], d[d >= lo]
            if len(cand) == 0:
                continue
            in_range = cand[d <= hi]
            self.lm[i] = self.rng.choice(in_range) if len(in_range) else cand[np.argmin(d)]
            self.bad[i] = True

    def _detect(self, k: int, uv: np.ndarray, visible: np.ndarray) -> None:
        """Add visible untracked landmarks, fewest-occupied grid cell first, spaced apart."""
        cfg, rng = self.cfg, self.rng
        free = visible.copy()
        free[self.lm] = False
        cand = rng.permutation(np.nonzero(free)[0])
        if len(cand) == 0:
            return
        w, h = self.calib.resolution
        gx, gy = cfg.grid

        def cell(p: np.ndarray) -> np.ndarray:
            cx = np.clip((p[:, 0] * gx / w).astype(int), 0, gx - 1)
            cy = np.clip((p[:, 1] * gy / h).astype(int), 0, gy - 1)
            return cy * gx + cx

        occupied = np.bincount(cell(uv[self.lm]), minlength=gx * gy)
        taken = uv[self.lm]
        if len(taken):
            near = _min_dist(uv[cand], taken) < cfg.min_spacing_px
            cand = cand[~near]
        cand_cell = cell(uv[cand])
        new = []
        while len(cand) and len(self.id) + len(new) < cfg.max_features:
            j = int(np.argmin(occupied[cand_cell]))  # first of the emptiest cells (random order)
            c = cand[j]
            new.append(c)
            occupied[cand_cell[j]] += 1
            far = np.linalg.norm(uv[cand] - uv[c], axis=1) >= cfg.min_spacing_px
            cand, cand_cell = cand[far], cand_cell[far]
        self._add(k, np.asarray(new, dtype=np.int64))

    def _add(self, k: int, lm: np.ndarray) -> None:
        cfg, rng, n = self.cfg, self.rng, len(lm)
        life = np.maximum(1, np.ceil(rng.exponential(self.mean_life_frames, n))).astype(np.int64)
        outlier = rng.random(n) < cfg.outlier_fraction
        jumps = outlier & (rng.random(n) < 0.5)
        offset = np.zeros((n, 2))
        n_off = int((outlier & ~jumps).sum())
        angle = rng.uniform(0.0, 2.0 * np.pi, n_off)
        mag = rng.uniform(*cfg.outlier_offset_px, n_off)
        offset[outlier & ~jumps] = mag[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
        switch = np.where(jumps, k + rng.integers(2, 20, n), -1)
        self.id = np.concatenate([self.id, self.next_id + np.arange(n)])
        self.next_id += n
        self.lm = np.concatenate([self.lm, lm])
        self.death = np.concatenate([self.death, k + life])
        self.offset = np.concatenate([self.offset, offset])
        self.switch = np.concatenate([self.switch, switch])
        self.bad = np.concatenate([self.bad, outlier & ~jumps])


def _min_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each row of ``a`` to its nearest row of ``b``."""
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[0]


def _jittered_pixels(gt: GroundTruth, calib: CameraCalib, t_ns: np.ndarray, P_W: np.ndarray,
                     uv: np.ndarray, sigma_s: float, rng: np.random.Generator) -> np.ndarray:
    """Pixels seen from the pose at ``t + dt``, ``dt ~ N(0, sigma_s^2)``, stamped at ``t``."""
    t_j = t_ns + np.round(rng.normal(0.0, sigma_s, len(t_ns)) * 1e9).astype(np.int64)
    T_WC = camera_poses(gt, calib, t_j)
    ok = np.isfinite(T_WC[:, 0, 0])
    X_C = np.einsum("nji,nj->ni", T_WC[ok, :3, :3], P_W[ok] - T_WC[ok, :3, 3])
    out = uv.copy()
    out[ok] = camera.project(calib, X_C)
    return out
