"""The policies ctrlbox ships: DT, DLSTM and BC checkpoints for ``stabilize`` and ``swingup``.

They are ordinary checkpoints (a JSON config and safetensors weights, no training state),
installed with the package under ``ctrlbox/learned/pretrained/NAME``, and listed with where they
came from in ``pretrained/index.json``: task, model, dataset and its SHA-256, budget, the return
over the grid's 30 evaluation episodes, and the SHA-256 of the weights. ``--checkpoint
pretrained:NAME`` picks one; a learned controller given no checkpoint takes the one of its task.
``make pretrained`` rebuilds them all (``experiments/pretrained.toml`` through the grid, then
:func:`ship`).

Every ``pretrained:NAME`` load checks the shipped files against the index first
(:func:`resolve`): the SHA-256 of ``model.safetensors`` and, where the index lists it, of
``config.json``. Weights edited together with the checkpoint's own recorded hash are refused
there. The index itself is checked too (a damaged one is named, not read as "none shipped"), and
so are its names (letters, digits, ``-``, ``_``, ``.``: a name cannot point out of the folder).
An ONNX export of a shipped policy goes to a cache of the user's (:func:`onnx_cache_path`),
never into the installed package.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Annotated, Any

import typer

PRETRAINED_DIR = Path(__file__).with_name("pretrained")
INDEX_FILE = "index.json"
PREFIX = "pretrained:"
MAX_INDEX_BYTES = 1 << 20
NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
FIX = (
    "restore the shipped files (reinstall ctrlbox; in a clone: git checkout -- learned/pretrained) "
    "or rebuild them with `make pretrained`"
)


class PretrainedError(ValueError):
    """An unknown shipped policy, or a shipped file that does not match its index."""


def _folder(folder: Path | None) -> Path:
    return PRETRAINED_DIR if folder is None else folder  # read when called: tests point it away


def _entry_problem(entry: Any) -> str | None:
    if not isinstance(entry, dict):
        return f"an entry is {type(entry).__name__}, not an object"
    for key in ("name", "task", "model"):
        if not isinstance(entry.get(key), str):
            return f"an entry's `{key}` is {entry.get(key)!r}, not a string"
    if not NAME.fullmatch(entry["name"]) or ".." in entry["name"]:
        return f"the name {entry['name']!r} is not a folder name of the shipped set"
    for key in ("weights_sha256", "config_sha256"):
        value = entry.get(key)
        if (key == "weights_sha256" or key in entry) and not (
            isinstance(value, str) and re.fullmatch(r"[0-9a-f]{64}", value)
        ):
            return f"{entry['name']}'s `{key}` is {value!r}, not a SHA-256"
    for key in ("return_mean", "return_std", "steps"):
        value = entry.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
            return f"{entry['name']}'s `{key}` is {value!r}, not a number"
    return None


def index(folder: Path | None = None) -> list[dict[str, Any]]:
    """The shipped policies' entries (empty when none are shipped); a damaged index raises
    :class:`PretrainedError` naming it."""
    from ctrlbox.learned.safe_read import UnusableFileError, read_file

    path = _folder(folder) / INDEX_FILE
    try:
        data = read_file(path, MAX_INDEX_BYTES)
    except UnusableFileError as exc:
        raise PretrainedError(f"the shipped policies' index {exc}: {FIX}") from None
    if data is None:
        return []
    try:
        policies = json.loads(data.decode("utf-8"))["policies"]
        problem = None if isinstance(policies, list) else "`policies` is not a list"
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        problem = f"does not parse as JSON ({exc})"
    except (KeyError, TypeError):
        problem = "has no `policies` list"
    if problem is None:
        problem = next(filter(None, map(_entry_problem, policies)), None)
    if problem is not None:
        raise PretrainedError(f"the shipped policies' index {path} is damaged: {problem}: {FIX}")
    return policies


def names(folder: Path | None = None) -> list[str]:
    return [entry["name"] for entry in index(folder)]


def file_sha256(data: bytes, text: bool = False) -> str:
    """The SHA-256 the index records: of the bytes, and of a text file (config.json) with its
    line ends as written (a checkout that turned them into CRLF still matches)."""
    return hashlib.sha256(data.replace(b"\r\n", b"\n") if text else data).hexdigest()


def _sha256(path: Path, text: bool) -> str:
    from ctrlbox.learned.checkpoint import MAX_MODEL_BYTES, WEIGHTS_MARGIN
    from ctrlbox.learned.safe_read import UnusableFileError, read_file

    try:
        data = read_file(path, MAX_MODEL_BYTES + WEIGHTS_MARGIN)
    except UnusableFileError as exc:
        raise PretrainedError(f"shipped file {exc}: {FIX}") from None
    if data is None:
        raise PretrainedError(f"shipped file {path} is missing: {FIX}")
    return file_sha256(data, text)


def check_files(entry: dict[str, Any], folder: Path | None = None) -> Path:
    """The folder of the shipped policy ``entry``, after its files' SHA-256 were compared with
    the index's: the weights always, ``config.json`` where the index lists its hash."""
    from ctrlbox.learned.checkpoint import CONFIG_FILE, WEIGHTS_FILE

    path = _folder(folder) / entry["name"]
    for file, key in ((WEIGHTS_FILE, "weights_sha256"), (CONFIG_FILE, "config_sha256")):
        if key not in entry:
            continue
        actual = _sha256(path / file, text=file == CONFIG_FILE)
        if actual != entry[key]:
            what = {"weights_sha256": "its weights are not the indexed ones"}.get(
                key, "its config.json is not the indexed one"
            )
            raise PretrainedError(
                f"shipped policy {entry['name']}: {what}: {path / file} has SHA-256 {actual}, "
                f"the index lists {entry[key]}: {FIX}"
            )
    return path


def resolve(ref: str, folder: Path | None = None, *, verify: bool = True) -> Path:
    """The folder of ``pretrained:NAME`` (its files checked against the index unless
    ``verify=False``); an unknown name lists the shipped ones."""
    name = ref.removeprefix(PREFIX)
    entries = index(folder)
    entry = next((e for e in entries if e["name"] == name), None)
    if entry is None:
        shipped = (
            ", ".join(e["name"] for e in entries) or "none (build them with `make pretrained`)"
        )
        raise PretrainedError(f"no shipped policy {name!r}; shipped: {shipped}")
    return check_files(entry, folder) if verify else _folder(folder) / name


def default_for(task: str, model: str, folder: Path | None = None) -> str | None:
    """``pretrained:NAME`` of the shipped ``model`` for ``task``, or None."""
    for entry in index(folder):
        if entry["task"] == task and entry["model"] == model:
            return PREFIX + entry["name"]
    return None


def onnx_cache_path(name: str, weights_sha256: str) -> Path:
    """Where an ONNX export of shipped policy ``name`` is kept: the user's cache
    (``$XDG_CACHE_HOME/ctrlbox/onnx``, by default ``~/.cache/ctrlbox/onnx``), named with the
    weights' hash, so that an export of other weights is never picked up."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "ctrlbox" / "onnx" / f"{name}-{weights_sha256[:12]}.onnx"


def inside_shipped_set(path: Path) -> bool:
    """Whether ``path`` lies in the installed package's folder of shipped policies."""
    try:
        path.resolve().relative_to(PRETRAINED_DIR.resolve())
    except ValueError:
        return False
    return True


# A return below this fails the task: the report's line (ctrlbox.analysis.report.stats.FAILS) under
# which a run has fallen, or never swung up, in most of its episodes (the best hold ~6.0).
FAILS_BELOW = 3.0


def fails_task(entry: dict[str, Any]) -> bool:
    """Whether a shipped policy's indexed return is below :data:`FAILS_BELOW`."""
    value = entry.get("return_mean")
    return isinstance(value, int | float) and value < FAILS_BELOW


def ship(
    name: str, checkpoint: Path, summary: dict[str, Any], folder: Path | None = None
) -> dict[str, Any]:
    """Copy a trained checkpoint's weights and config into the shipped set as ``name`` (no
    optimizer state), and enter it in the index with ``summary`` (task, model, dataset, budget,
    returns) and the SHA-256 of its weights and config. Returns its index entry."""
    from ctrlbox.atomic import write_json
    from ctrlbox.learned.checkpoint import checkpoint_info, load_checkpoint, save_checkpoint

    folder = _folder(folder)
    if not NAME.fullmatch(name) or ".." in name:
        raise PretrainedError(f"{name!r} is not a name for a shipped policy")
    model, config, meta = load_checkpoint(checkpoint)
    meta = dict(meta)
    train_config = dict(meta.get("train_config", {}))
    train_config.pop("out", None)  # a folder of the machine that trained it
    meta["train_config"] = train_config
    meta.pop("step", None)
    target = folder / name
    save_checkpoint(target, model, config, meta)
    entry = {
        "name": name,
        **summary,
        "weights_sha256": checkpoint_info(target)["weights_sha256"],
        "config_sha256": file_sha256((target / "config.json").read_bytes(), text=True),
    }
    entries = [e for e in index(folder) if e["name"] != name] + [entry]
    entries.sort(key=lambda e: (e["task"], e["model"]))
    write_json(folder / INDEX_FILE, {"policies": entries}, indent=1)
    return entry


def verify(name: str, folder: Path | None = None) -> None:
    """Raise :class:`PretrainedError` unless the shipped files are the ones the index names, and
    :class:`~ctrlbox.learned.checkpoint.CheckpointError` unless they load."""
    from ctrlbox.learned.checkpoint import checkpoint_info, load_checkpoint

    path = resolve(name, folder)  # the files' SHA-256 against the index
    entry = next(e for e in index(folder) if e["name"] == path.name)
    load_checkpoint(path)  # the weights' SHA-256 against the checkpoint's own config
    if checkpoint_info(path)["weights_sha256"] != entry["weights_sha256"]:
        raise PretrainedError(f"shipped policy {path.name}: its weights are not the indexed ones")


def pretrained(
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the list as JSON on one line.")
    ] = False,
) -> None:
    """List the policies ctrlbox ships (use one with --checkpoint pretrained:NAME).

    Example: ctrlbox run --controller dlstm --checkpoint pretrained:stabilize-dlstm --task stabilize
    """
    import sys

    from rich.table import Table

    from ctrlbox.console import fail, make_console

    try:
        entries = index()
    except PretrainedError as exc:
        fail(str(exc))
    if json_out:
        marked = [{**e, "fails_task": fails_task(e)} for e in entries]
        sys.stdout.write(json.dumps(marked) + "\n")
        return
    console = make_console()
    if not entries:
        console.print("no shipped policies in this install (build them with `make pretrained`)")
        return
    rows = [
        (
            e["name"],
            e["task"],
            e["model"],
            str(e.get("dataset", "—")),
            f"{e.get('steps', '?')} steps, {e.get('precision', 'fp32')}",
            f"{e.get('return_mean', float('nan')):.3f} ± {e.get('return_std', float('nan')):.3f}",
            "fails its task" if fails_task(e) else "",
        )
        for e in entries
    ]
    failing = any(row[-1] for row in rows)
    heads = ("name", "task", "model", "dataset", "budget", "return (30 ep.)", "note")
    count = len(heads) if failing else len(heads) - 1
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads[:count])]
    title = "shipped policies (--checkpoint pretrained:NAME)"
    # The name and the dataset id are what a user types next: never cut. Where the full table
    # does not fit, the dataset goes on a line under the name (which holds task and model).
    if console.width >= sum(widths) + 3 * count + 1:
        table = Table(title=title)
        for head in heads[:count]:
            table.add_column(head, no_wrap=head in ("name", "dataset", "note"))
        for row in rows:
            cells = list(row[:count])
            if cells[-1] == "fails its task":
                cells[-1] = "[red]fails its task[/]"
            table.add_row(*cells)
    else:
        table = Table(title=title, box=None, pad_edge=False, header_style="bold underline")
        table.add_column("name / dataset", no_wrap=True)
        table.add_column("budget")
        table.add_column("return (30 ep.)", no_wrap=True)
        for name, _, _, dataset, budget, ret, note in rows:
            budget = budget.replace(", ", "\n")
            ret += "\n[red]fails its task[/]" if note else ""
            table.add_row(f"{name}\n[dim]{dataset}[/]", budget, ret)
    console.print(table)
    if failing:
        console.print(
            f"fails its task: a return below {FAILS_BELOW:.1f}, the line under which the report "
            "counts a run as fallen (or never swung up) in most episodes; shipped as trained"
        )
    console.print("a learned controller given no --checkpoint runs the one of its --task")
