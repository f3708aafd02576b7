"""Checkpoints: a folder with a JSON config and safetensors weights. No pickle anywhere.

Layout of a checkpoint folder::

    config.json            format marker and version, model kind, the config dataclass's
                           fields, meta (task, dataset id, state_mean/state_std, obs size,
                           max action, code version, training step, ...), SHA-256 of each
                           tensor file, and the non-tensor part of the training state
    model.safetensors      the model's state_dict
    training.safetensors   optional: the tensors of the training state (AdamW moments, step
                           counters, RNG state) for ``--resume``

Writes are atomic: everything is written into a temporary folder next to the target, flushed,
and renamed into place. An existing checkpoint is renamed away first, the new one renamed in,
and only then the old one deleted; if the second rename fails the old one is put back
(:func:`ctrlbox.atomic.replace_folder`). Other files in the folder (the learning curve, an
exported ``policy.onnx``, which records the weights' SHA-256 it came from) are carried into the
new folder. A crash between the two renames leaves both complete folders (``.NAME.old-*`` and
``.NAME.tmp-*``) next to the target, and :func:`load_checkpoint` says so.

Loading refuses, with :class:`CheckpointError` and the reason, anything that does not fit:
missing files, a file that is not a regular file (a folder, a device, a symlink loop), a file over
its cap (``config.json`` :data:`MAX_CONFIG_BYTES`; the weights the size their config implies plus
:data:`WEIGHTS_MARGIN`, for a model of at most :data:`MAX_MODEL_BYTES`; the training state
:data:`TRAINING_FACTOR` times that plus the margin), a JSON that does not parse or lacks its keys
or has them of the wrong type, a tensor file whose SHA-256 differs from the recorded one
(truncated or modified), a model kind, task or observation size other than the expected one, and
weights whose names or shapes do not fit the config. Every file is read at most its cap: a symlink
to ``/dev/zero`` is refused, not read until memory runs out.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ctrlbox.atomic import folder_mode, replace_folder, write_synced
from ctrlbox.learned.models import MODELS, kind_of, make_config
from ctrlbox.learned.safe_read import UnusableFileError, read_file

FORMAT = "ctrlbox-checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TRAINING_FILE = "training.safetensors"
# Caps on what loading reads. The paper's models are 0.6-3.2 MB of weights; config.json holds the
# meta and the training state's non-tensor part (kB).
MAX_CONFIG_BYTES = 16 << 20
MAX_MODEL_BYTES = 512 << 20  # the largest model (its state_dict) a config may ask for
WEIGHTS_MARGIN = 1 << 20  # beyond the tensors' bytes: safetensors' header (4 kB for a DT)
TRAINING_FACTOR = 3  # AdamW's two moments a parameter, and the step counters and RNG states


class CheckpointError(Exception):
    """A checkpoint is missing, damaged, or does not fit what the caller expects."""


# --- saving ----------------------------------------------------------------------------------


def save_checkpoint(
    folder: str | os.PathLike,
    model: torch.nn.Module,
    config: Any,
    meta: dict[str, Any],
    *,
    training_state: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint folder atomically (replacing an existing checkpoint there).

    Parameters
    ----------
    folder : path
        The checkpoint folder. An existing folder there must be a checkpoint (or empty).
    model : torch.nn.Module
        The model; its ``state_dict`` is saved.
    config : DTConfig, DLSTMConfig or BCConfig
        Its config; the kind is derived from its type.
    meta : dict
        Must hold ``task`` and ``state_mean``/``state_std`` (length ``state_dim``); may hold
        ``dataset_id``, ``step``, ``code_version`` and any other JSON-serializable entries.
        ``kind``, ``obs_dim`` and ``max_action`` are filled in from the config (and checked
        against it if given).
    training_state : dict, optional
        For resuming: e.g. ``{"optimizer": opt.state_dict(), "scheduler": sched.state_dict()}``.
        Nested dicts, lists, tuples, tensors and JSON scalars; tensors go to safetensors.

    Returns
    -------
    Path
        The checkpoint folder.
    """
    folder = Path(folder)
    kind = kind_of(config)
    meta = _complete_meta(kind, config, meta)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    weights_bytes = st_save(weights, metadata={"format": "pt"})
    info: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "config": dataclasses.asdict(config),
        "meta": meta,
        "weights_sha256": hashlib.sha256(weights_bytes).hexdigest(),
    }
    files = {WEIGHTS_FILE: weights_bytes}
    if training_state is not None:
        tensors: dict[str, torch.Tensor] = {}
        info["training_state"] = _to_json_tree(training_state, tensors)
        files[TRAINING_FILE] = st_save(tensors)
        info["training_sha256"] = hashlib.sha256(files[TRAINING_FILE]).hexdigest()
    files[CONFIG_FILE] = (json.dumps(info, indent=2, default=_numpy_to_json) + "\n").encode()

    _refuse_overwriting_other_things(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
    try:
        os.chmod(tmp, folder_mode())  # mkdtemp's 0700 would survive the rename: use the umask
        for name, data in files.items():
            write_synced(tmp / name, data)
        _keep_other_files(folder, tmp, set(files) | {TRAINING_FILE})
        replace_folder(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _complete_meta(kind: str, config: Any, meta: dict[str, Any]) -> dict[str, Any]:
    from ctrlbox import __version__

    meta = dict(meta)
    derived = {"kind": kind, "obs_dim": config.state_dim, "max_action": float(config.max_action)}
    for key, value in derived.items():
        if key in meta and meta[key] != value:
            raise ValueError(f"meta[{key!r}]={meta[key]!r} contradicts the config ({value!r})")
        meta[key] = value
    if not isinstance(meta.get("task"), str):
        raise ValueError("meta must name the task (meta['task'], a string)")
    for key in ("state_mean", "state_std"):
        if key not in meta:
            raise ValueError(f"meta must hold {key!r} (the state normalization)")
        values = np.asarray(meta[key], dtype=np.float64).ravel()
        if values.shape != (config.state_dim,):
            raise ValueError(
                f"meta[{key!r}] has {values.size} values, state_dim is {config.state_dim}"
            )
        meta[key] = values.tolist()
    meta.setdefault("dataset_id", None)
    meta.setdefault("step", 0)
    meta.setdefault("code_version", __version__)
    return meta


def _numpy_to_json(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    raise TypeError(f"meta holds a {type(obj).__name__}, which JSON cannot store")


def _refuse_overwriting_other_things(folder: Path) -> None:
    # Replacing removes the old folder: make sure it is a checkpoint, not a user's run folder.
    if not folder.exists():
        return
    if not folder.is_dir():
        raise CheckpointError(f"{folder} exists and is not a folder; not overwriting it")
    if any(folder.iterdir()) and _read_info(folder, quiet=True) is None:
        raise CheckpointError(
            f"{folder} exists and is not a ctrlbox checkpoint; not overwriting it"
        )


def _keep_other_files(folder: Path, tmp: Path, own: set[str]) -> None:
    """Carry what else lives in the folder (learning curve, an exported policy.onnx) into the new
    one, hard-linked where the file system allows; the checkpoint's own files are replaced."""
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        if path.name in own or not path.is_file() or path.is_symlink():
            continue
        try:
            os.link(path, tmp / path.name)
        except OSError:
            shutil.copy2(path, tmp / path.name)


# Training state: a nested structure; tensors replaced by {"__tensor__": key}, dicts with
# non-string keys (optimizer state is keyed by parameter index) and tuples tagged.


def _to_json_tree(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = obj.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            return {k: _to_json_tree(v, tensors) for k, v in obj.items()}
        if all(isinstance(k, int) for k in obj):
            return {"__intdict__": [[k, _to_json_tree(v, tensors)] for k, v in obj.items()]}
        raise TypeError("training_state dict keys must be all str or all int")
    if isinstance(obj, tuple):
        return {"__tuple__": [_to_json_tree(v, tensors) for v in obj]}
    if isinstance(obj, list):
        return [_to_json_tree(v, tensors) for v in obj]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"cannot store a {type(obj).__name__} in a training state")


def _from_json_tree(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__tensor__"}:
            return tensors[obj["__tensor__"]]
        if set(obj) == {"__intdict__"}:
            return {int(k): _from_json_tree(v, tensors) for k, v in obj["__intdict__"]}
        if set(obj) == {"__tuple__"}:
            return tuple(_from_json_tree(v, tensors) for v in obj["__tuple__"])
        return {k: _from_json_tree(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_json_tree(v, tensors) for v in obj]
    return obj


# --- loading ---------------------------------------------------------------------------------


def checkpoint_info(folder: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's parsed ``config.json`` (kind, config, meta), without loading weights.

    Raises
    ------
    CheckpointError
        If the folder or its config is missing or does not parse as a ctrlbox checkpoint.
    """
    folder = Path(folder)
    if not folder.is_dir():
        leftovers = sorted(p.name for p in folder.parent.glob(f".{folder.name}.*-*"))
        hint = f" (an interrupted save left {', '.join(leftovers)} next to it)" if leftovers else ""
        raise CheckpointError(f"checkpoint folder {folder} does not exist{hint}")
    return _read_info(folder)


def _read_info(folder: Path, quiet: bool = False) -> dict[str, Any] | None:
    path = folder / CONFIG_FILE
    try:
        data = read_file(path, MAX_CONFIG_BYTES)
        if data is None:
            raise CheckpointError(f"checkpoint {folder} has no {CONFIG_FILE}")
        try:
            info = json.loads(data.decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise CheckpointError(f"{path} does not parse as JSON: {e}") from None
    except UnusableFileError as e:
        if quiet:
            return None
        raise CheckpointError(f"checkpoint file {e}") from None
    except CheckpointError:
        if quiet:
            return None
        raise
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        if quiet:
            return None
        raise CheckpointError(f"{path} is not a ctrlbox checkpoint (no format: {FORMAT!r})")
    if quiet:
        return info
    if info.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {info.get('format_version')!r}; "
            f"this ctrlbox reads version {FORMAT_VERSION}"
        )
    missing = [k for k in ("kind", "config", "meta", "weights_sha256") if k not in info]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}")
    problem = _info_problem(info)
    if problem:
        raise CheckpointError(f"{path} is damaged: {problem}")
    return info


def _is_sha256(value: Any) -> bool:
    return (
        isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)
    )


def _finite_numbers(value: Any, n: int | None = None, positive: bool = False) -> bool:
    ok = isinstance(value, list) and (n is None or len(value) == n)
    return ok and all(
        isinstance(v, int | float)
        and not isinstance(v, bool)
        and math.isfinite(v)
        and (v > 0 or not positive)
        for v in value
    )


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _info_problem(info: dict[str, Any]) -> str | None:
    """What is wrong with the keys of a parsed config.json, or None (the config's own fields
    are checked by :func:`make_config` when the model is built)."""
    kind, config, meta = info["kind"], info["config"], info["meta"]
    if not isinstance(kind, str):
        return f"`kind` is {kind!r}, not a model name ({', '.join(MODELS)})"
    if not isinstance(config, dict):
        return f"`config` is a {type(config).__name__}, not an object"
    if not isinstance(meta, dict):
        return f"`meta` is a {type(meta).__name__}, not an object"
    for key in ("weights_sha256", "training_sha256"):
        if key in info and not _is_sha256(info[key]):
            return f"`{key}` is {info[key]!r}, not a SHA-256 (64 hex digits)"
    if not isinstance(meta.get("task"), str):
        return f"`meta.task` is {meta.get('task')!r}, not a task name"
    obs_dim = meta.get("obs_dim")
    if isinstance(obs_dim, bool) or not isinstance(obs_dim, int) or obs_dim < 1:
        return f"`meta.obs_dim` is {obs_dim!r}, not a positive integer"
    for key, positive in (("state_mean", False), ("state_std", True)):
        if not _finite_numbers(meta.get(key), obs_dim, positive):
            must = "positive finite numbers" if positive else "finite numbers"
            return f"`meta.{key}` must be a list of {obs_dim} {must}, is {meta.get(key)!r:.60}"
    for key in ("max_action", "return_scale"):
        if key in meta and not (_number(meta[key]) and meta[key] > 0):
            return f"`meta.{key}` is {meta[key]!r}, not a positive finite number"
    if meta.get("target_return") is not None and not _number(meta["target_return"]):
        return f"`meta.target_return` is {meta['target_return']!r}, not a finite number"
    return None


def _read_tensors(path: Path, sha256: str, max_bytes: int) -> dict[str, torch.Tensor]:
    try:
        data = read_file(path, max_bytes)
    except UnusableFileError as e:
        raise CheckpointError(f"checkpoint file {e}") from None
    if data is None:
        raise CheckpointError(f"checkpoint file {path} is missing")
    digest = hashlib.sha256(data).hexdigest()
    if digest != sha256:
        raise CheckpointError(
            f"{path} ({len(data)} bytes) does not match the SHA-256 recorded in {CONFIG_FILE}: "
            "the file is truncated, damaged or was replaced"
        )
    try:
        return st_load(data)
    except Exception as e:  # safetensors raises its own SafetensorError on bad headers
        raise CheckpointError(f"{path} is not a readable safetensors file: {e}") from None


def _describe(kind: str, task: Any, obs_dim: Any) -> str:
    return f"a {kind!r} model for task {task!r} with observation size {obs_dim}"


def load_checkpoint(
    folder: str | os.PathLike,
    expect_kind: str | None = None,
    expect_task: str | None = None,
    expect_obs_dim: int | None = None,
) -> tuple[torch.nn.Module, Any, dict[str, Any]]:
    """Load a checkpoint folder, refusing one that is damaged or does not fit.

    Parameters
    ----------
    folder : path
        The checkpoint folder.
    expect_kind, expect_task, expect_obs_dim : optional
        What the caller needs; a checkpoint that differs in any of them is refused.

    Returns
    -------
    model : torch.nn.Module
        In eval mode, on the CPU.
    config : DTConfig, DLSTMConfig or BCConfig
    meta : dict
        As saved (task, state_mean, state_std, obs_dim, max_action, ...).

    Raises
    ------
    CheckpointError
        With the reason.
    """
    folder = Path(folder)
    info = checkpoint_info(folder)
    kind, meta = info["kind"], info["meta"]
    task, obs_dim = meta.get("task"), meta.get("obs_dim")
    wrong = [
        (what, want)
        for what, want, have in (
            ("model kind", expect_kind, kind),
            ("task", expect_task, task),
            ("observation size", expect_obs_dim, obs_dim),
        )
        if want is not None and want != have
    ]
    if wrong:
        wanted = ", ".join(f"{what} {want!r}" for what, want in wrong)
        fits = ""
        if any(what == "task" for what, _ in wrong):
            fits = f": run it with --task {task}"
        if any(what == "model kind" for what, _ in wrong):
            fits += f"{': run' if not fits else ', and'} it as --controller {kind}"
        raise CheckpointError(
            f"checkpoint {folder} is {_describe(kind, task, obs_dim)}; expected {wanted}{fits}"
        )
    if kind not in MODELS:
        raise CheckpointError(f"checkpoint {folder} has unknown model kind {kind!r}")
    config = _make_config(folder, kind, info["config"], meta)
    model_bytes = _model_bytes(folder, kind, config)
    weights = _read_tensors(
        folder / WEIGHTS_FILE, info["weights_sha256"], model_bytes + WEIGHTS_MARGIN
    )
    with torch.random.fork_rng(devices=[]):  # building the model must not move the global RNG
        model = MODELS[kind][1](config)
    _check_fit(folder, model, weights)
    model.load_state_dict(weights, strict=True)
    return model.eval(), config, meta


def _make_config(folder: Path, kind: str, fields: dict[str, Any], meta: dict[str, Any]) -> Any:
    try:
        config = make_config(kind, **fields)
    except (TypeError, ValueError, OverflowError) as e:
        raise CheckpointError(f"checkpoint {folder} has an invalid {kind} config: {e}") from None
    state_dim = getattr(config, "state_dim", None)
    if state_dim != meta["obs_dim"]:
        raise CheckpointError(
            f"{folder / CONFIG_FILE} is damaged: its config's state_dim {state_dim!r} is not "
            f"meta.obs_dim {meta['obs_dim']}"
        )
    return config


def _model_bytes(folder: Path, kind: str, config: Any) -> int:
    """The bytes of the state_dict ``config`` makes, measured on torch's meta device (nothing
    allocated); a config asking for more than :data:`MAX_MODEL_BYTES` is refused."""
    try:
        with torch.random.fork_rng(devices=[]), torch.device("meta"):
            shapes = MODELS[kind][1](config).state_dict()
    except (TypeError, ValueError, RuntimeError, OverflowError) as e:
        raise CheckpointError(f"checkpoint {folder} has an invalid {kind} config: {e}") from None
    size = sum(v.numel() * v.element_size() for v in shapes.values())
    if size > MAX_MODEL_BYTES:
        raise CheckpointError(
            f"{folder / CONFIG_FILE} asks for a {kind} model of {size / (1 << 20):.0f} MiB of "
            f"weights, more than the {MAX_MODEL_BYTES >> 20} MiB ctrlbox loads: the config is "
            "damaged"
        )
    return size


def _check_fit(folder: Path, model: torch.nn.Module, weights: dict[str, torch.Tensor]) -> None:
    expected = model.state_dict()
    problems = [f"missing {k}" for k in expected if k not in weights]
    problems += [f"unexpected {k}" for k in weights if k not in expected]
    problems += [
        f"{k}: {tuple(weights[k].shape)} {weights[k].dtype} in the file, "
        f"{tuple(v.shape)} {v.dtype} for the config"
        for k, v in expected.items()
        if k in weights and (weights[k].shape != v.shape or weights[k].dtype != v.dtype)
    ]
    if problems:
        shown = "; ".join(problems[:6]) + (
            f"; and {len(problems) - 6} more" if len(problems) > 6 else ""
        )
        raise CheckpointError(f"weights in {folder} do not fit its config: {shown}")


def load_training_state(folder: str | os.PathLike) -> dict[str, Any] | None:
    """The training state saved with the checkpoint (for ``--resume``), or None if there is none.

    Raises
    ------
    CheckpointError
        If the checkpoint or its training file is missing or damaged.
    """
    folder = Path(folder)
    info = checkpoint_info(folder)
    if "training_state" not in info:
        return None
    kind = info["kind"]
    if kind not in MODELS:
        raise CheckpointError(f"checkpoint {folder} has unknown model kind {kind!r}")
    config = _make_config(folder, kind, info["config"], info["meta"])
    cap = TRAINING_FACTOR * _model_bytes(folder, kind, config) + WEIGHTS_MARGIN
    tensors = _read_tensors(folder / TRAINING_FILE, info.get("training_sha256", ""), cap)
    try:
        return _from_json_tree(info["training_state"], tensors)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{folder / TRAINING_FILE} does not fit {CONFIG_FILE}: {e}") from None
