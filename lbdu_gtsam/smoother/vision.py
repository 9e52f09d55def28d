"""Feature tracks as smart factors in a fixed-lag window.

A track is cut into *segments*, one smart factor each, on distorted pixels
(:class:`~lbdu_gtsam.smoother.graph.SmartCamera`). While a segment grows it
is removed and re-added with the new observation in the same update (the
fixed-lag smoother's ``update`` takes no ``ISAM2UpdateParams``, so a grown smart
factor cannot be announced as changed). When the segment's oldest keyframe
leaves the window the factor is left in the graph, so the smoother marginalizes
it with that keyframe and its information stays in the marginal prior; the
track's later observations start a new segment. (Dropping the leaving
observation instead, the usual workaround for GTSAM #1976, throws the visual
information away: on perfect simulated data that made the estimate 20x worse
than IMU alone.) Each observation is therefore used in exactly one factor, and
two segments of one track are treated as two landmarks (no measurement counted
twice, only their common point is not exploited).

Explicit landmarks (``GenericProjectionFactor`` + ``Point3`` variables) were
tried first: they needed a weak prior and a parallax gate to stay determined and
ran at about 0.1x real time (many more variables in iSAM2), so they are not offered.
"""

from __future__ import annotations

import gtsam
import numpy as np

from lbdu_gtsam.smoother.graph import GraphOptions, SmartCamera


class SmartTracks:
    """Segment bookkeeping between the smoother's updates."""

    def __init__(self, cam: SmartCamera, opts: GraphOptions) -> None:
        self.cam, self.opts = cam, opts
        self.segment: dict[int, list[tuple[int, np.ndarray]]] = {}  # track -> [(kf, uv_px)]
        self.factor: dict[int, int] = {}                            # track -> smoother index
        self.added: list[int] = []
        self.first = 0
        self.stats = {"smart_factors_added": 0, "smart_factors_marginalized": 0,
                      "observations_outside_camera_model": 0}

    def reset(self) -> None:
        """Forget every segment (after the window was rebuilt)."""
        self.segment.clear()
        self.factor.clear()
        self.added = []

    def on_keyframe(self, n: int, w0: int, obs: list[tuple[int, np.ndarray]],
                    graph: gtsam.NonlinearFactorGraph) -> list[int]:
        """Add keyframe ``n``'s observations ``[(track, xy_norm)]`` to ``graph``;
        ``w0`` is the first keyframe that stays in the window after this update.
        Returns the smoother indices of the factors to remove."""
        for tid in [t for t, seg in self.segment.items() if seg[0][0] < w0]:
            del self.segment[tid]
            if self.factor.pop(tid, None) is not None:
                self.stats["smart_factors_marginalized"] += 1
        remove, self.added = [], []
        uv, usable = self.cam.measure(np.array([xy for _, xy in obs]).reshape(-1, 2))
        self.stats["observations_outside_camera_model"] += int(len(obs) - usable.sum())
        for (tid, _), z, ok in zip(obs, uv, usable):
            if not ok:
                continue
            seg = self.segment.setdefault(tid, [])
            seg.append((n, z))
            if tid in self.factor:
                remove.append(self.factor.pop(tid))
            if len(seg) >= self.opts.min_track_obs:
                graph.add(self.cam.smart(seg))
                self.added.append(tid)
        self.first = graph.size() - len(self.added)
        self.stats["smart_factors_added"] += len(self.added)
        return remove

    def after_update(self, new_indices: list[int]) -> None:
        """Record the smoother's indices of the factors added by :meth:`on_keyframe`."""
        for m, tid in enumerate(self.added):
            self.factor[tid] = int(new_indices[self.first + m])
        self.added = []
