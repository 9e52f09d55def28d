"""The experiment grid: one ``Cell`` per (sequence, protocol, estimator, mode, repeat).

Seeds derive from ``(sequence, repeat)`` only, so every method sees the same
semi-synthetic features in the same repeat (a paired comparison).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import asdict, dataclass, field


def seed_for(sequence: str, repeat: int) -> int:
    """Stable 31-bit seed from the sequence name and repeat index.

    sha256, not ``hash()``: Python's string hash is salted per process, and cells
    run in other processes (or other machines under Ray).
    """
    digest = hashlib.sha256(f"{sequence}/{repeat}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class Cell:
    """One estimator run. ``protocol`` is a dict like ``{"outage": [50, 3]}``."""

    experiment: str
    sequence: str
    estimator: str
    bias: str
    noise: str
    repeat: int
    protocol: tuple[tuple[str, object], ...] = ()
    extra: tuple[tuple[str, object], ...] = field(default=())

    @property
    def seed(self) -> int:
        return seed_for(self.sequence, self.repeat)

    @property
    def protocol_dict(self) -> dict:
        return dict(self.protocol)

    @property
    def key(self) -> str:
        """Filesystem-safe unique id; also the cache key for skipping finished cells.

        A readable prefix plus a digest of every field (experiment and ``extra``
        included, numbers normalized so 5 and 5.0 agree): two cells share a key
        only if they are the same run.
        """
        proto = "-".join(f"{k}{_fmt(v)}" for k, v in self.protocol) or "noprotocol"
        seq = self.sequence.replace("/", "_")
        ident = json.dumps(_canonical(self._fields()), sort_keys=True)
        digest = hashlib.sha256(ident.encode()).hexdigest()[:10]
        return (f"{seq}__{proto}__{self.estimator}__{self.bias}-{self.noise}"
                f"__r{self.repeat}__{digest}")

    def _fields(self) -> dict:
        d = asdict(self)
        d["protocol"] = dict(self.protocol)
        d["extra"] = dict(self.extra)
        return d

    def to_json(self) -> dict:
        return {**self._fields(), "seed": self.seed, "key": self.key}


def _canonical(v: object) -> object:
    """Numbers as floats, sequences as lists: one spelling per value for the digest."""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, dict):
        return {str(k): _canonical(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_canonical(x) for x in v]
    return str(v)


def _fmt(v: object) -> str:
    if isinstance(v, (list, tuple)):
        return "x".join(_fmt(x) for x in v)
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    return str(v).replace(".", "p")


def expand(experiment: str, sequences: list[str], estimators: list[str],
           modes: list[tuple[str, str]], repeats: int,
           protocols: list[dict] | None = None) -> list[Cell]:
    """Cartesian product in a fixed order (the same on every executor)."""
    protocols = protocols or [{}]
    cells = []
    for seq, proto, est, (bias, noise), r in itertools.product(
            sequences, protocols, estimators, modes, range(repeats)):
        cells.append(Cell(experiment, seq, est, bias, noise, r,
                          tuple(sorted((k, _freeze(v)) for k, v in proto.items()))))
    return cells


def _freeze(v: object) -> object:
    return tuple(v) if isinstance(v, list) else v


def cell_from_json(d: dict) -> Cell:
    return Cell(d["experiment"], d["sequence"], d["estimator"], d["bias"], d["noise"],
                int(d["repeat"]),
                tuple(sorted((k, _freeze(v)) for k, v in d.get("protocol", {}).items())),
                tuple(sorted((k, _freeze(v)) for k, v in d.get("extra", {}).items())))


def dumps(obj: object) -> str:
    return json.dumps(obj, indent=2, sort_keys=True, default=float)
