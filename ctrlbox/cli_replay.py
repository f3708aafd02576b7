"""``ctrlbox controllers`` (what is registered) and ``ctrlbox replay`` (recordings and hardware
logs in the Rerun viewer); registered on the ``ctrlbox`` app by ctrlbox/cli.py."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ctrlbox.cli_output import err_console, fail, make_console

REPLAYER_GROUP = "ctrlbox.replayers"


def _registry_table(title: str, group: str, column: str, describe: Any) -> Any:
    """A table of the entries of ``group``: name, module, and ``describe(loaded object)``; an
    entry that does not load says why in its row (a broken plugin must not hide the others)."""
    from rich.table import Table

    from ctrlbox.registry import registered

    table = Table(title=title)
    for name in ("name", "provided by", column):
        table.add_column(name)
    for name, ep in registered(group).items():
        try:
            text = describe(ep.load())
        except Exception as exc:
            text = f"[red]cannot load: {exc}[/]"
        table.add_row(name, ep.value.split(":")[0], text)
    return table


def controllers() -> None:
    """List the registered controllers and targets (built in and from plugins), with each
    target's options.

    Example: ctrlbox controllers
    """
    from ctrlbox.cli_output import flag_names
    from ctrlbox.registry import CONTROLLER_GROUP, TARGET_GROUP

    def first_line(obj: Any) -> str:
        return (obj.__doc__ or "").strip().splitlines()[0]

    def flags(cls: Any) -> str:
        record = getattr(cls, "Options", None)
        return ", ".join(flag_names(record)) if record else "none"

    console = make_console()
    console.print(
        _registry_table(
            "controllers (entry-point group ctrlbox.controllers)",
            CONTROLLER_GROUP,
            "description",
            first_line,
        )
    )
    console.print(
        "Compose a swing-up and a stabilizer with --handover, e.g. "
        "`ctrlbox run -c energy --handover lqr`."
    )
    console.print(
        _registry_table(
            "targets (entry-point group ctrlbox.targets): ctrlbox run --target NAME",
            TARGET_GROUP,
            "its options (flags of ctrlbox run)",
            flags,
        )
    )


def replay(
    path: Annotated[
        Path, typer.Argument(help="A Rerun recording (.rrd), or a hardware log (.tlog).")
    ],
    web: Annotated[bool, typer.Option(help="Open the web viewer (bound to 127.0.0.1).")] = False,
    save: Annotated[
        Path | None,
        typer.Option(help="Write the recording (a .tlog converted) to this .rrd, open nothing."),
    ] = None,
    screenshot: Annotated[
        Path | None,
        typer.Option(help="Render the laid-out recording headless to this .png (needs Vulkan)."),
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option(
            help="Draw the state, the input and the α phase portrait to this .png with "
            "matplotlib (no GPU or Vulkan needed)."
        ),
    ] = None,
) -> None:
    """Open a recording, or a hardware run's MAVLink log, in the Rerun viewer.

    Without a display: --web, --save PATH.rrd, --screenshot PATH.png or --plot PATH.png.
    Example: ctrlbox replay swingup.rrd   (or: ctrlbox replay ctrlbox-20261213-120000.tlog)
    """
    from importlib.metadata import entry_points

    from ctrlbox.recording import ReplayError
    from ctrlbox.recording import replay as open_replay

    # Other formats come from plugins: entry-point group ctrlbox.replayers, named by suffix.
    replayers = {ep.name: ep for ep in entry_points(group=REPLAYER_GROUP)}
    if path.suffix != ".rrd" and path.suffix not in replayers:
        fail(f"cannot replay {path.name}: known formats are .rrd, {', '.join(replayers)}")
    if sum((web, save is not None, screenshot is not None, plot is not None)) > 1:
        fail("choose one of --web, --save, --screenshot and --plot")
    if save is not None and save.suffix != ".rrd":
        fail(f"--save needs a .rrd path, got {save}")
    if screenshot is not None and screenshot.suffix != ".png":
        fail(f"--screenshot needs a .png path, got {screenshot}")
    if plot is not None:
        _plot(path, plot)
        return
    opener = open_replay if path.suffix == ".rrd" else replayers[path.suffix].load()
    how = {k: v for k, v in (("save", save), ("screenshot", screenshot)) if v is not None}
    try:
        opener(path, web=web, **how)
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    except (ReplayError, OSError) as exc:
        fail(str(exc), code=1)
    for what, where in (("recording", save), ("screenshot", screenshot)):
        if where is not None:
            err_console.print(f"{what} saved to {where}")


def _plot(path: Path, out: Path) -> None:
    """``replay --plot``: the recording as a matplotlib figure (ctrlbox.recording.plot)."""
    from ctrlbox.recording import ReplayError, check_recording
    from ctrlbox.recording.plot import plot_recording

    if out.suffix != ".png":
        fail(f"--plot needs a .png path, got {out}")
    if path.suffix != ".rrd":
        fail(
            f"--plot reads .rrd recordings, not {path.suffix}: convert first with "
            f"`ctrlbox replay {path} --save {path.with_suffix('.rrd')}`"
        )
    try:
        check_recording(path)
        plot_recording(path, out)
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    except (ReplayError, OSError) as exc:
        fail(str(exc), code=1)
    err_console.print(f"plot saved to {out}")
