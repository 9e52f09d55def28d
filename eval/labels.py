"""The IMU modes ``(bias, noise)`` the experiments compare, and their names in tables."""

from __future__ import annotations

import re

RAW_FIXED = ("raw", "fixed")
LEARNED_LEARNED = ("learned", "learned")
RAW_TUNED = ("raw", "tuned")
LEARNED_TUNED = ("learned", "tuned")
MODE_LABELS = {RAW_FIXED: "Raw+Fixed", ("learned", "fixed"): "Learned+Fixed",
               ("raw", "learned"): "Raw+Learned", LEARNED_LEARNED: "Learned+Learned",
               RAW_TUNED: "Raw+Tuned", LEARNED_TUNED: "Learned+Tuned",
               ("raw", "learned-floored"): "Raw+Floored",
               ("learned", "learned-floored"): "Learned+Floored"}


def short_name(sequence: str) -> str:
    """Table label: ``MH_04_difficult`` -> ``MH_04``, ``dataset-room2_512_16`` -> ``room2``."""
    m = re.match(r"^(MH_\d\d|V\d_\d\d)_", sequence)
    if m:
        return m.group(1)
    m = re.match(r"^dataset-(\w+?)_\d+_\d+$", sequence)
    return m.group(1) if m else sequence
