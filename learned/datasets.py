"""Offline datasets of the ctrlbox tasks (Furuta and gym), stored in Minari's format: write, read
and list them.

A dataset lives where Minari keeps its local datasets (``~/.minari/datasets``, or the folder named
by ``MINARI_DATASETS_PATH``), so ``minari.load_dataset(dataset_id)`` reads it anywhere, and where
ctrlbox is installed ``recover_environment()`` builds our gymnasium environment.

Ids follow Minari's ``namespace/name-vN`` rule; ctrlbox names its datasets
``ctrlbox/<task>/<name>-v<N>`` (see :func:`dataset_id_for`), e.g. ``ctrlbox/swingup/ppo-expert-v0``.

An episode's arrays are laid out as :mod:`ctrlbox.learned.episodes` describes. The ctrlbox
metadata (task, behaviour, quality, returns, and what the collector adds) is kept under the key
``"ctrlbox"`` of the dataset's ``metadata.json``.

A write never leaves a half-written dataset: Minari builds it under a hidden temporary root in the
same folder (Minari and :func:`list_datasets` skip hidden folders), it is read back, and the
finished folder is renamed into place. ``MINARI_DATASETS_PATH`` is switched for the build, so
writes must not run in parallel threads of one process.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

import ctrlbox
from ctrlbox.atomic import replace_folder
from ctrlbox.learned.choices import QUALITIES
from ctrlbox.learned.episodes import DatasetError, check_episode, trajectory_quality
from ctrlbox.learned.safe_read import UnusableFileError, read_file
from ctrlbox.results import EpisodeResult
from ctrlbox.tasks import get_task

NAMESPACE = "ctrlbox"
METADATA_KEY = "ctrlbox"
DATA_FORMAT = "arrow"  # Minari's default, HDF5, needs h5py
_TMP_PREFIX = ".ctrlbox-tmp-"


class DatasetNotFoundError(DatasetError, LookupError):
    """No dataset has the asked-for id."""


class DatasetExistsError(DatasetError):
    """A dataset with the id exists already (pass ``overwrite=True`` to replace it)."""


# ---------------------------------------------------------------------- ids and the root
def dataset_root() -> Path:
    """Minari's local dataset folder (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``)."""
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path())


def dataset_id_for(task: str, name: str) -> str:
    """The Minari id of dataset ``name`` of ``task``: ``ctrlbox/<task>/<name>-v<N>``.

    ``name`` without a version gets ``-v0``; a ``name`` that contains a ``/`` is taken as a whole
    id. Raises :class:`DatasetError` for an id Minari would refuse.
    """
    get_task(task)
    dataset_id = name if "/" in name else f"{NAMESPACE}/{task}/{name}"
    if "/" not in name and not _has_version(name):
        dataset_id += "-v0"
    _parse_id(dataset_id)
    return dataset_id


def _has_version(name: str) -> bool:
    head, sep, version = name.rpartition("-v")
    return bool(sep and head and version.isdigit())


def _parse_id(dataset_id: str) -> tuple[str | None, str, int]:
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        return parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise DatasetError(
            f"invalid dataset id {dataset_id!r}: ids look like namespace/name-vN, "
            "e.g. ctrlbox/swingup/ppo-expert-v0, and a name holds only letters, digits, '-' "
            "and '_' (Minari's rule; no '.')"
        ) from None


@contextlib.contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point Minari at ``root`` for the duration of the block."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


# ---------------------------------------------------------------------- writing
def write_dataset(
    dataset_id: str,
    episodes: Sequence[EpisodeResult | Mapping[str, Any]],
    task: str,
    behavior: str,
    quality: str,
    extra_metadata: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
    attachments: Mapping[str, Path] | None = None,
    description: str | None = None,
    show_progress: bool = False,
) -> Path:
    """Write ``episodes`` of ``task`` as Minari dataset ``dataset_id`` and return its folder.

    ``episodes`` are the loop's :class:`EpisodeResult` or dicts with the keys of the module's
    table. ``extra_metadata`` (JSON-ready) joins the ctrlbox metadata; ``attachments`` are folders
    copied into the dataset folder under the given names (e.g. the behaviour policy). An existing
    id is refused unless ``overwrite``. ``show_progress`` shows the writing's progress on stderr.
    """
    spec = get_task(task)
    if quality not in QUALITIES:
        raise DatasetError(f"unknown quality {quality!r}; valid qualities: {', '.join(QUALITIES)}")
    namespace, _, _ = _parse_id(dataset_id)
    if not episodes:
        raise DatasetError("a dataset needs at least one episode")
    checked = [check_episode(i, ep, spec.horizon, spec) for i, ep in enumerate(episodes)]
    root = dataset_root()
    final = root / dataset_id
    if final.exists() and not overwrite:
        raise DatasetExistsError(
            f"dataset {dataset_id} exists at {final}; choose another name or overwrite it"
        )
    returns = [float(ep["rewards"].sum()) for ep in checked]
    meta = {
        "task": spec.name,
        "env_id": spec.env_id,
        "behavior": behavior,
        "quality": quality,
        "episodes": len(checked),
        "steps": int(sum(len(ep["rewards"]) for ep in checked)),
        "returns": returns,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "return_max": float(np.max(returns)),
        "tq": trajectory_quality(returns, spec),
        "infos": ["x", *checked[0]["infos"]],
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "ctrlbox_version": ctrlbox.__version__,
        **dict(extra_metadata or {}),
    }
    tmp_root = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=root))
    try:
        built = _build(tmp_root, dataset_id, checked, meta, description, show_progress)
        for name, folder in (attachments or {}).items():
            shutil.copytree(folder, built / name)
        if namespace is not None:
            _ensure_namespace(namespace)
        final.parent.mkdir(parents=True, exist_ok=True)
        replace_folder(built, final, trash_dir=tmp_root)  # an old one waits in the hidden root
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return final


def _build(
    tmp_root: Path,
    dataset_id: str,
    episodes: list[dict[str, Any]],
    meta: dict[str, Any],
    description: str | None,
    show_progress: bool = False,
) -> Path:
    """Write the dataset under ``tmp_root``, an episode at a time, and read it back.

    Minari's own writer re-measures the whole folder after every episode (``get_size`` walks
    every file): quadratic, 100 of the 107 s that 500 InvertedPendulum episodes took. The size is
    measured once at the end instead, and the episodes go in one by one behind a progress bar.
    """
    from unittest import mock

    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    from ctrlbox.console import progress_bar

    buffers = [
        EpisodeBuffer(
            id=i,
            observations=ep["observations"],
            actions=ep["actions"],
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
            infos={"x": ep["states"], **ep["infos"]},
        )
        for i, ep in enumerate(episodes)
    ]
    env_id = meta["env_id"]
    real_size = MinariStorage.get_size
    with (
        _minari_root(tmp_root),
        warnings.catch_warnings(),
        mock.patch.object(MinariStorage, "get_size", lambda self: 0.0),
        progress_bar("writing episodes", len(buffers), show_progress, every_s=10.0) as done,
    ):
        warnings.simplefilter("ignore", UserWarning)  # Minari's nags about missing emails
        dataset = minari.create_dataset_from_buffers(
            dataset_id,
            buffers[:1],
            env=env_id,
            eval_env=env_id,
            algorithm_name=meta["behavior"],
            author="ctrlbox",
            code_permalink=f"ctrlbox {meta['ctrlbox_version']} (ctrlbox.learned.collect)",
            description=description or describe(meta),
            data_format=DATA_FORMAT,
        )
        done(1)
        for i, buffer in enumerate(buffers[1:], start=2):
            dataset.storage.update_episodes([buffer])
            done(i)
        size = real_size(dataset.storage)
        dataset.storage.update_metadata({METADATA_KEY: meta, "dataset_size": size})
    built = tmp_root / dataset_id
    if show_progress:
        from ctrlbox.console import err_console

        err_console.print("reading it back, then moving it into place ...", highlight=False)
    # Read it back before it becomes visible: the counts must match what was handed over.
    stored = _open(built / "data", dataset_id)
    if stored.total_episodes != len(episodes) or stored.total_steps != meta["steps"]:
        raise DatasetError(f"dataset {dataset_id} did not read back whole")
    return built


def _noise(meta: Mapping[str, Any]) -> float:
    noise = meta.get("action_noise")
    ok = isinstance(noise, int | float) and not isinstance(noise, bool) and noise == noise
    return float(noise) if ok else 0.0


def behavior_label(meta: Mapping[str, Any]) -> str:
    """What made the data, noise included: ``lqr``, ``lqr with 0.5 V action noise``, ``lqr with
    0.5 V action noise (intended labels)`` (the actions are the expert's before the noise)."""
    label = str(meta.get("behavior", "?"))
    noise = _noise(meta)
    if noise > 0:
        label += f" with {noise:g} V action noise"
        if meta.get("action_labels") == "intended":
            label += " (intended labels)"
    return label


def describe(meta: Mapping[str, Any]) -> str:
    """The Minari description of a dataset: quality, behaviour with its noise, task, env."""
    quality = str(meta.get("quality", ""))
    what = "data" if quality == "expert" and _noise(meta) > 0 else f"{quality} data"
    return (
        f"{what} of {behavior_label(meta)} on the ctrlbox task {meta.get('task')} "
        f"({meta.get('env_id')})"
    )


def _ensure_namespace(namespace: str) -> None:
    from minari.namespace import create_namespace, list_local_namespaces

    if namespace not in list_local_namespaces():
        with contextlib.suppress(ValueError):  # created meanwhile by another writer
            create_namespace(namespace)


# ---------------------------------------------------------------------- reading
def _open(data_path: Path, dataset_id: str) -> Any:
    from minari import MinariDataset

    try:
        return MinariDataset(data_path)
    except Exception as exc:  # Minari raises ValueError, KeyError, AssertionError, ArrowInvalid
        raise DatasetError(
            f"dataset {dataset_id} at {data_path.parent} is corrupt or unreadable: {exc!r}"
        ) from exc


def _local_ids(root: Path) -> list[str]:
    """Ids of the Minari datasets under ``root`` (folders with ``data/``), hidden ones skipped."""
    ids = []
    for dirpath, dirnames, _ in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        if "data" in dirnames:
            ids.append(Path(dirpath).relative_to(root).as_posix())
            dirnames.clear()
    return ids


def dataset_path(dataset_id: str) -> Path:
    """The folder of dataset ``dataset_id``; an unknown id lists the ones that exist."""
    root = dataset_root()
    path = root / dataset_id
    if not (path / "data").is_dir():
        known = _local_ids(root)
        raise DatasetNotFoundError(
            f"no dataset {dataset_id!r} under {root}; datasets there: "
            + (", ".join(known) if known else "none (create one with `ctrlbox collect`)")
        )
    return path


MAX_METADATA_BYTES = 64 << 20  # metadata.json lists every episode's return: ~20 bytes each


def _read_metadata(path: Path) -> Any:
    """The parsed ``metadata.json`` at ``path``, read at most :data:`MAX_METADATA_BYTES` (a
    symlink to ``/dev/zero`` is refused, not read until memory runs out); OSError or ValueError
    (JSONDecodeError, UnicodeDecodeError, UnusableFileError) when it cannot be read."""
    data = read_file(path, MAX_METADATA_BYTES)
    if data is None:
        raise FileNotFoundError(f"no such file: {path}")
    return json.loads(data.decode("utf-8"))


def dataset_info(dataset_id: str) -> dict[str, Any]:
    """The ctrlbox metadata of dataset ``dataset_id`` (task, behaviour, quality, returns, ...)."""
    path = dataset_path(dataset_id) / "data" / "metadata.json"
    try:
        raw = _read_metadata(path)
    except UnusableFileError as exc:  # a folder, a device, a symlink loop: the message names it
        raise DatasetError(f"dataset {dataset_id}: {exc}") from exc
    except (OSError, ValueError) as exc:
        raise DatasetError(f"dataset {dataset_id}: unreadable {path}: {exc}") from exc
    if not isinstance(raw, dict) or not isinstance(raw.get(METADATA_KEY), dict):
        raise DatasetError(f"dataset {dataset_id} was not written by ctrlbox (no ctrlbox metadata)")
    meta = raw[METADATA_KEY]
    if not isinstance(meta.get("task"), str):
        raise DatasetError(
            f"dataset {dataset_id}: {path} is damaged: its task is {meta.get('task')!r}, not a "
            "task name"
        )
    return meta


def load_episodes(dataset_id: str) -> list[dict[str, Any]]:
    """Every episode of dataset ``dataset_id`` as dicts of arrays (the module's table)."""
    path = dataset_path(dataset_id)
    dataset = _open(path / "data", dataset_id)
    episodes = []
    try:
        for ep in dataset.iterate_episodes():
            infos = dict(ep.infos)
            episodes.append(
                {
                    "observations": ep.observations,
                    "actions": ep.actions,
                    "rewards": ep.rewards,
                    "terminations": ep.terminations,
                    "truncations": ep.truncations,
                    "states": infos.pop("x"),
                    "infos": infos,
                }
            )
    except Exception as exc:  # missing files, broken arrow data, a missing "x"
        raise DatasetError(
            f"dataset {dataset_id} at {path} is corrupt or unreadable: {exc!r}"
        ) from exc
    steps = sum(len(ep["rewards"]) for ep in episodes)
    if len(episodes) != dataset.total_episodes or steps != dataset.total_steps:
        # pyarrow reads a folder whose data files are gone as no episodes at all
        raise DatasetError(
            f"dataset {dataset_id} at {path} is corrupt: its metadata lists "
            f"{dataset.total_episodes} episodes ({dataset.total_steps} steps), its data files "
            f"hold {len(episodes)} ({steps} steps)"
        )
    return episodes


# ---------------------------------------------------------------------- listing
@dataclass(frozen=True)
class DatasetRow:
    """One line of ``ctrlbox datasets``; ``error`` says why a dataset could not be read."""

    id: str
    task: str = ""
    behavior: str = ""
    quality: str = ""
    episodes: int = 0
    steps: int = 0
    return_mean: float = float("nan")
    return_std: float = float("nan")
    tq: float = float("nan")
    path: str = ""
    error: str | None = None
    action_noise: float = 0.0  # V, of the classical collectors' command noise
    action_labels: str = ""  # with noise: applied or intended

    @property
    def behavior_label(self) -> str:
        """The behaviour with its noise, e.g. ``lqr with 0.5 V action noise``."""
        return behavior_label(self.as_dict())

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def list_datasets() -> list[DatasetRow]:
    """The ctrlbox datasets under :func:`dataset_root` (others are skipped), sorted by id."""
    root = dataset_root()
    rows = []
    for dataset_id in _local_ids(root):
        path = root / dataset_id
        try:
            raw = _read_metadata(path / "data" / "metadata.json")
            if METADATA_KEY not in raw:
                continue  # a Minari dataset, but not one of ours
            meta = raw[METADATA_KEY]
            if raw.get("dataset_id") != dataset_id:
                raise DatasetError(f"its metadata names it {raw.get('dataset_id')!r}")
            returns = np.asarray(meta["returns"], dtype=float)
            rows.append(
                DatasetRow(
                    id=dataset_id,
                    task=meta["task"],
                    behavior=meta["behavior"],
                    quality=meta["quality"],
                    episodes=int(raw["total_episodes"]),
                    steps=int(raw["total_steps"]),
                    return_mean=float(np.mean(returns)),
                    return_std=float(np.std(returns)),
                    tq=trajectory_quality(returns, meta["task"]),
                    path=str(path),
                    action_noise=_noise(meta),
                    action_labels=str(meta.get("action_labels", "")),
                )
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            rows.append(DatasetRow(id=dataset_id, path=str(path), error=f"corrupt: {exc}"))
    return rows
