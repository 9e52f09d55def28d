"""Train/test splits (the learned-IMU literature's, limited to the sequences available)."""

from __future__ import annotations

SPLITS: dict[str, dict[str, list[str]]] = {
    "euroc": {
        "train": ["MH_03_medium", "MH_05_difficult", "V1_02_medium", "V2_01_easy"],
        "test": ["MH_04_difficult", "V1_01_easy", "V1_03_difficult", "V2_02_medium"],
    },
    "tumvi": {
        "train": ["dataset-room1_512_16", "dataset-room3_512_16", "dataset-room5_512_16"],
        "test": ["dataset-room2_512_16", "dataset-room4_512_16", "dataset-room6_512_16"],
    },
}


def split(dataset: str, part: str) -> list[str]:
    """Sequence folder names of ``part`` ('train' or 'test') of ``dataset``."""
    if dataset not in SPLITS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {sorted(SPLITS)}")
    return list(SPLITS[dataset][part])
