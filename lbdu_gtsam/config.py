"""One YAML file per run or experiment, as OpenVINS / Kimera-VIO keep estimator
settings: ``lbdu run --config run.yaml``, ``lbdu experiment --config exp.yaml``.

A run file (:class:`RunFile`, ``lbdu run --print-config`` writes the defaults)::

    data: V2_02_medium        # ASL sequence folder
    estimator: msckf          # msckf | smoother | batch
    imu: {model: null, bias: raw, noise: fixed, max_gap_s: null, gaps: error,
          integration: null}  # null: the model's scheme, else midpoint
    vision: {source: simulate, seed: 0, camera_path: ground-truth}   # or smoothed
    protocols: {outage: null, distortion: null}
    init: {mode: gt, start_ns: null}
    duration_s: null
    options: {msckf: ..., smoother: ..., batch: ..., rest: ..., camera: ...}

Every section and key is optional (a missing one keeps its default); an unknown key
is a :class:`~lbdu_gtsam.errors.DataError` naming it and the valid ones. Command-line
flags the user gave override the file (:func:`merge`). Relative paths are read from
the current directory, like the flags. ``lbdu run`` saves the resolved file as
``config.yaml`` in its output folder (absolute paths), so ``lbdu run --config
OUT/config.yaml --out OUT2`` repeats the run; ``run.json`` holds the same under ``config``.

An experiment file (:class:`ExperimentFile`): the grid fixes the estimators' IMU
modes and protocols, so its sections are the experiment's name, ``data``, ``imu``
(the model directories), ``grid``, ``protocols`` (the outage start), ``executor``
and the same ``options`` as a run's::

    experiment: nominal
    data: /data                 # root holding euroc/ and/or tumvi/
    imu: {models: [euroc=runs/euroc_model], integration: null}
    vision: {camera_path: ground-truth}
    grid: {repeats: 3, estimators: [msckf, smoother], sequences: null, duration_s: null}
    protocols: {outage_start_s: 50.0}
    executor: {kind: local, workers: null, ray_address: null}
    options: {msckf: {window: 10}}
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from lbdu_gtsam.choices import (BiasMode, CameraPath, Distortion, EstimatorName, Executor,
                                ImuGapMode, InitMode, Integration, NoiseMode)
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.eval.experiments import OUTAGE_START_S
from lbdu_gtsam.options import EstimatorOptions, from_mapping, to_mapping


@dataclass(frozen=True)
class ImuSection:
    """``model``: a model directory from ``lbdu train`` (needed unless raw + fixed);
    ``max_gap_s``, ``gaps``: ``--max-imu-gap``, ``--imu-gaps`` (:mod:`lbdu_gtsam.imu_gaps`);
    ``integration``: ``--integration`` (None: the model's scheme, else midpoint)."""

    model: Path | None = None
    bias: BiasMode = BiasMode.RAW
    noise: NoiseMode = NoiseMode.FIXED
    max_gap_s: float | None = None
    gaps: ImuGapMode = ImuGapMode.ERROR
    integration: Integration | None = None


@dataclass(frozen=True)
class VisionSection:
    """``source``: simulate | tracks:FILE | klt | none; ``seed`` of the synthetic tracks;
    ``camera_path``: what the synthetic camera follows (:mod:`lbdu_gtsam.vision.camera_path`)."""

    source: str = "simulate"
    seed: int = 0
    camera_path: CameraPath = CameraPath.GROUND_TRUTH


@dataclass(frozen=True)
class ProtocolsSection:
    """``outage``: ``"S:D"`` drops all features from S s for D s; ``distortion``: a ramp."""

    outage: str | None = None
    distortion: Distortion | None = None


@dataclass(frozen=True)
class InitSection:
    """``mode``: gt | static; ``start_ns`` (gt only): start at this stamp or after."""

    mode: InitMode = InitMode.GT
    start_ns: int | None = None


@dataclass(frozen=True)
class RunFile:
    """A run as a YAML file (module doc); :func:`to_run_config` makes the RunConfig."""

    data: Path | None = None
    estimator: str = EstimatorName.MSCKF.value   # a name in runner.ESTIMATORS
    imu: ImuSection = field(default_factory=ImuSection)
    vision: VisionSection = field(default_factory=VisionSection)
    protocols: ProtocolsSection = field(default_factory=ProtocolsSection)
    init: InitSection = field(default_factory=InitSection)
    duration_s: float | None = None
    options: EstimatorOptions = field(default_factory=EstimatorOptions)


def read_yaml(path: str | Path) -> dict:
    """A YAML mapping from ``path`` (empty file: {}); bad YAML names its line."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.MarkedYAMLError as e:
        line = e.problem_mark.line + 1 if e.problem_mark is not None else None
        raise DataError(path, f"invalid YAML: {e.problem}", line=line) from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise DataError(path, f"expected a mapping of config sections, got {type(data).__name__}")
    return dict(data)


def merge(base: Mapping, override: Mapping) -> dict:
    """``base`` with ``override`` on top, section by section (nested dicts merge)."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) \
            else v
    return out


def nested(flat: Mapping[str, object]) -> dict:
    """``{"imu.bias": "raw"}`` -> ``{"imu": {"bias": "raw"}}``; None values are left out
    (a flag the user did not give)."""
    out: dict = {}
    for dotted, v in flat.items():
        if v is None:
            continue
        *parents, leaf = dotted.split(".")
        d = out
        for p in parents:
            d = d.setdefault(p, {})
        d[leaf] = v
    return out


def load_run_file(path: str | Path | None, flags: Mapping[str, object] | None = None) -> RunFile:
    """The :class:`RunFile` of ``path`` (None: the defaults) with ``flags`` (dotted keys,
    :func:`nested`) on top."""
    from lbdu_gtsam.runner import ESTIMATORS

    data = read_yaml(path) if path is not None else {}
    where = str(path) if path is not None else "command line"
    rf = from_mapping(RunFile, merge(data, nested(flags or {})), where)
    if rf.estimator not in ESTIMATORS:
        raise DataError(where, f"expected one of {', '.join(sorted(ESTIMATORS))}, got "
                        f"{rf.estimator!r}", field="estimator")
    return rf


def to_run_config(rf: RunFile):
    """The runner's :class:`~lbdu_gtsam.runner.RunConfig` of ``rf`` (``data`` required)."""
    from lbdu_gtsam.runner import RunConfig

    if rf.data is None:
        raise DataError("--data", "no sequence given: pass --data or set data: in --config")
    from lbdu_gtsam.pretrained import resolve_model

    return RunConfig(data=rf.data, estimator=rf.estimator, model=resolve_model(rf.imu.model),
                     bias=rf.imu.bias,
                     noise=rf.imu.noise, vision=rf.vision.source, outage=rf.protocols.outage,
                     distortion=rf.protocols.distortion, seed=rf.vision.seed, init=rf.init.mode,
                     duration_s=rf.duration_s, options=rf.options, start_ns=rf.init.start_ns,
                     max_imu_gap_s=rf.imu.max_gap_s, imu_gaps=rf.imu.gaps,
                     integration=rf.imu.integration, camera_path=rf.vision.camera_path)


def run_file_of(cfg) -> RunFile:
    """The inverse of :func:`to_run_config`, with the paths made absolute (so the saved
    file repeats the run from any directory)."""
    vision = cfg.vision
    if vision.startswith("tracks:"):
        vision = "tracks:" + str(Path(vision[len("tracks:"):]).resolve())
    model = Path(cfg.model).resolve() if cfg.model is not None else None
    return RunFile(data=Path(cfg.data).resolve(), estimator=str(cfg.estimator),
                   imu=ImuSection(model, cfg.bias, cfg.noise, cfg.max_imu_gap_s, cfg.imu_gaps,
                                  cfg.integration),
                   vision=VisionSection(vision, cfg.seed, cfg.camera_path),
                   protocols=ProtocolsSection(cfg.outage, cfg.distortion),
                   init=InitSection(cfg.init, cfg.start_ns), duration_s=cfg.duration_s,
                   options=cfg.options)


def run_config_dict(cfg) -> dict:
    """``cfg`` as the plain nested dict of its run file (``run.json``'s ``config``)."""
    return to_mapping(run_file_of(cfg))


class _Dumper(yaml.SafeDumper):
    """Block mappings, inline lists (``init_sigma: [0.01, ...]``, a ``T_BC`` row each)."""

    def ignore_aliases(self, data) -> bool:
        return True


_Dumper.add_representer(list, lambda d, v: d.represent_sequence(
    "tag:yaml.org,2002:seq", v, flow_style=not any(isinstance(x, list) for x in v)))


def dump_yaml(data: Mapping) -> str:
    """``data`` as block YAML in its own key order."""
    return yaml.dump(dict(data), Dumper=_Dumper, sort_keys=False, default_flow_style=False)


def write_config(path: Path, data: Mapping) -> None:
    path.write_text("# lbdu run config (lbdu run --config this file); see lbdu run "
                    "--print-config\n" + dump_yaml(data))


@dataclass(frozen=True)
class ModelsSection:
    """``models``: ``[DATASET=]DIR`` entries, as ``lbdu experiment --model``;
    ``integration``: ``--integration`` (None: each model's scheme, else midpoint)."""

    models: tuple[str, ...] = ()
    integration: Integration | None = None


@dataclass(frozen=True)
class GridSection:
    """``estimators``/``sequences``: None for the experiment's own."""

    repeats: int = 3
    estimators: tuple[str, ...] | None = None
    sequences: tuple[str, ...] | None = None
    duration_s: float | None = None


@dataclass(frozen=True)
class OutageStartSection:
    outage_start_s: float = OUTAGE_START_S


@dataclass(frozen=True)
class ExecutorSection:
    kind: Executor = Executor.LOCAL
    workers: int | None = None
    ray_address: str | None = None


@dataclass(frozen=True)
class CameraPathSection:
    """``camera_path``: what every cell's synthetic camera follows (:class:`VisionSection`)."""

    camera_path: CameraPath = CameraPath.GROUND_TRUTH


@dataclass(frozen=True)
class ExperimentFile:
    """An experiment as a YAML file (module doc)."""

    experiment: str | None = None
    data: Path | None = None
    imu: ModelsSection = field(default_factory=ModelsSection)
    vision: CameraPathSection = field(default_factory=CameraPathSection)
    grid: GridSection = field(default_factory=GridSection)
    protocols: OutageStartSection = field(default_factory=OutageStartSection)
    executor: ExecutorSection = field(default_factory=ExecutorSection)
    options: EstimatorOptions = field(default_factory=EstimatorOptions)


def load_experiment_file(path: str | Path | None,
                         flags: Mapping[str, object] | None = None) -> ExperimentFile:
    """The :class:`ExperimentFile` of ``path`` (None: the defaults) with ``flags`` on top."""
    data = read_yaml(path) if path is not None else {}
    where = str(path) if path is not None else "command line"
    ef = from_mapping(ExperimentFile, merge(data, nested(flags or {})), where)
    if ef.experiment is None or ef.data is None:
        missing = "experiment NAME" if ef.experiment is None else "--data"
        raise DataError(where, f"no {missing} given: pass it or set it in --config")
    return ef
