"""The ``ctrlbox`` command line: run controllers on targets, list the registry, replay runs."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

import ctrlbox.values as values
from ctrlbox.console import (
    JsonSummary,
    TaskName,
    check_number,
    err_console,
    exit_on_sigterm,
    fail,
    make_console,
    parse_flags,
    parse_kv,
    print_summary,
    progress_bar,
)
from ctrlbox.doctor import doctor, version_line
from ctrlbox.identify.command import identify
from ctrlbox.model.params import PARAMS_HELP

app = typer.Typer(
    name="ctrlbox",
    help="Control toolbox for the Furuta (rotary inverted) pendulum: simulate, control, record.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Rich's help tables cut option names at 80 columns ("--handover-ang…"); click's plain
    # layout keeps every name whole and wraps the help text instead.
    rich_markup_mode=None,
)


# Options that run, eval and excite share, each written once.
ControllerName = Annotated[
    str, typer.Option("--controller", "-c", help="Controller name (see `ctrlbox controllers`).")
]
ParamsOption = Annotated[str, typer.Option(help=PARAMS_HELP)]
PlantOption = Annotated[
    str | None,
    typer.Option(
        "--plant",
        help="Parameters of the simulated plant when they differ from the design's (--params): "
        "a model-mismatch study (sim only). Default: --params.",
    ),
]
RecordOption = Annotated[
    Path | None, typer.Option(help="Save a Rerun recording (.rrd) of the run.")
]


def _print_version(value: bool) -> None:
    if value:
        print(version_line())
        raise typer.Exit()


@app.callback()
def _top(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_print_version,
            is_eager=True,
            help="Print the versions of ctrlbox, python, torch and rerun-sdk, and exit.",
        ),
    ] = False,
) -> None:
    pass


@app.command(
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
    epilog="Each target's options are flags of run too, e.g. --sensor-model --sensor-noise 0.5 "
    "(sim), --port /dev/ttyACM0 --stale-periods 25 (hw): `ctrlbox controllers` lists every "
    "target's.",
)
def run(
    ctx: typer.Context,
    controller: ControllerName,
    task: Annotated[
        TaskName,
        typer.Option(help="Task: Furuta swingup or stabilize, or gym pendulum, inverted-pendulum."),
    ] = TaskName.swingup,
    target: Annotated[
        str | None,
        typer.Option(
            help="Target to drive (see `ctrlbox controllers`): `sim` (the Furuta tasks' default), "
            "`gymnasium` (the gym tasks' default: their environments), `hw` with ctrlbox.hw."
        ),
    ] = None,
    handover: Annotated[
        str | None,
        typer.Option(help="Stabilizer that takes over near upright (e.g. lqr, pd)."),
    ] = None,
    handover_angle: Annotated[
        float, typer.Option(help="Capture region of the handover, degrees from upright.")
    ] = 20.0,
    option: Annotated[
        list[str] | None,
        typer.Option("--option", "-o", help="Controller option KEY=VALUE (repeatable)."),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option(help="Checkpoint folder of a learned controller (dt, dlstm, bc)."),
    ] = None,
    target_return: Annotated[
        float | None,
        typer.Option(
            help="Return a learned policy is conditioned on (default: the dataset's best)."
        ),
    ] = None,
    handover_option: Annotated[
        list[str] | None,
        typer.Option("--handover-option", help="Stabilizer option KEY=VALUE (repeatable)."),
    ] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 1,
    seed: Annotated[int, typer.Option(help="Seed of start states and sensor noise.")] = 0,
    batch_size: Annotated[
        int, typer.Option(min=1, help="Episodes simulated in parallel (sim only).")
    ] = 1,
    params: ParamsOption = "paper",
    plant_params: PlantOption = None,
    integrator: Annotated[str, typer.Option(help="Plant integrator: rk4 or euler.")] = "rk4",
    backend: Annotated[
        str, typer.Option(help="Plant evaluation: auto (compiled C if a compiler is found), c, vm.")
    ] = "auto",
    realtime: Annotated[bool, typer.Option(help="Pace the loop in real time (250 Hz).")] = False,
    duration: Annotated[
        float | None, typer.Option(min=0.004, help="Seconds per episode (default: the task's 6 s).")
    ] = None,
    takeover_after: Annotated[
        float | None,
        typer.Option(
            help="The paper's rig experiment: --expert swings up and holds, then the controller "
            "takes over after this many seconds."
        ),
    ] = None,
    expert: Annotated[
        str, typer.Option(help="Expert of --takeover-after (a controller, or A+B handover).")
    ] = "energy+lqr",
    target_option: Annotated[
        list[str] | None,
        typer.Option(
            "--target-option",
            help="Target option KEY=VALUE (repeatable), the same as the target's flag "
            "(--KEY VALUE), e.g. stale_periods=25 (a wrong key lists them all).",
        ),
    ] = None,
    record: RecordOption = None,
    spawn: Annotated[bool, typer.Option(help="Stream the run to a live Rerun viewer.")] = False,
    json_out: JsonSummary = False,
) -> None:
    """Run a controller on a target and print a summary of the episodes.

    Example: ctrlbox run --controller energy --handover lqr --task swingup --episodes 30
    """
    from ctrlbox.controllers.base import ControlContext, ControllerError
    from ctrlbox.controllers.handover import HandoverOptions, HandoverSupervisor
    from ctrlbox.loop import LoopConfig, check_size, fit_realtime, overrun_share, overrun_warning
    from ctrlbox.loop import run as run_loop
    from ctrlbox.model import FurutaModel, FurutaParams
    from ctrlbox.registry import make_controller, target_class
    from ctrlbox.results import EpisodeResult
    from ctrlbox.targets.base import TargetConfig, TargetError
    from ctrlbox.tasks import check_controller, get_task
    from ctrlbox.tasks.furuta import start_region

    extra = list(ctx.args) if ctx is not None else []  # the target's flags (--port, ...)
    # Every number checked where it is parsed (typer's ranges let NaN and infinity through).
    angle_rule = values.rule_of(HandoverOptions, "handover_angle")
    check_number(handover_angle, "--handover-angle", rule=angle_rule)
    check_number(duration, "--duration", 0.0, low_open=True)
    check_number(takeover_after, "--takeover-after", 0.0)
    check_number(target_return, "--target-return")
    task_spec = get_task(task.value)
    if task_spec.is_gym:
        furuta_only = {
            "--target": target not in (None, "gymnasium"),
            "--handover": handover is not None,
            "--takeover-after": takeover_after is not None,
            # a Furuta target's options (--sensor-model, --port): the extra arguments
            " ".join(a for a in extra if a.startswith("--")) or "-": bool(extra),
            "--realtime": realtime,
            "--record/--spawn": record is not None or spawn,
            "--params/--integrator/--backend": (params, integrator, backend)
            != ("paper", "rk4", "auto"),
            "--plant": plant_params is not None,
        }
        given = [flag for flag, used in furuta_only.items() if used]
        if given:
            fail(
                f"{', '.join(given)}: Furuta-task options; task {task_spec.name!r} runs the "
                f"gymnasium environment {task_spec.env_id} (controller, -o, --checkpoint, "
                "--episodes, --seed, --batch-size, --duration apply)"
            )
    target = target or ("gymnasium" if task_spec.is_gym else "sim")
    if record is not None and record.suffix != ".rrd":
        fail(f"--record needs a .rrd path, got {record}")
    if plant_params is not None and target != "sim":
        fail(f"--plant sets the simulated plant: it runs on --target sim, not {target!r}")
    if handover is None and handover_angle != 20.0:
        fail("--handover-angle needs --handover (e.g. --handover lqr)")
    try:
        tgt_cls = target_class(target)
        # Each target declares and checks its own options (an Options dataclass, as controllers
        # do): its fields are flags of this command (--port, --sensor-model) and KEY=VALUE pairs
        # of --target-option; the core knows none of them. Checked now, before any work.
        target_record = getattr(tgt_cls, "Options", None)
        command = ctx.command_path if ctx is not None else "ctrlbox run"
        flags = parse_flags(extra, target_record, f"target {target!r}", command)
        target_options: dict = {**flags, **parse_kv(target_option, "--target-option")}

        def label(key: str) -> str:
            flag = "--" + key.replace("_", "-")
            return flag if key in flags else f"--target-option {key} (target {target!r})"

        values.parse(target_record, target_options, target, what="target", label=label)
        # A paced target (a rig) runs one episode at a time, as it comes.
        if getattr(tgt_cls, "paced", False) and batch_size > 1:
            fail(f"--batch-size > 1 runs on simulated targets, not on {target!r}")
        if getattr(tgt_cls, "paced", False) and episodes > 1:
            fail(f"--target {target} runs one episode at a time (set its length with --duration)")
        horizon = round(duration / task_spec.dt) if duration is not None else None
        check_size(episodes, min(batch_size, episodes), horizon or task_spec.horizon, task_spec.dt)
        design = plant = None
        if not task_spec.is_gym:
            preset = FurutaParams.preset(params)
            design = plant = FurutaModel(preset, integrator=integrator, backend=backend)
            if plant_params is not None:  # a mismatch: designed on --params, run on --plant
                simulated = FurutaParams.preset(plant_params)
                plant = FurutaModel(simulated, integrator=integrator, backend=backend)
        ctx = ControlContext(model=design, dt=task_spec.dt, task=task_spec.name)
        options: dict = parse_kv(option, "--option")
        if checkpoint is not None:
            options["checkpoint"] = str(checkpoint)
        if target_return is not None:
            options["target_return"] = target_return
        check_controller(controller, task_spec)
        ctrl = make_controller(controller, ctx, **options)
        name = controller
        if handover is not None:
            stab = make_controller(handover, ctx, **parse_kv(handover_option, "--handover-option"))
            ctrl = HandoverSupervisor(ctrl, stab, HandoverOptions(handover_angle=handover_angle))
            name = f"{controller}+{handover}"
        elif handover_option:
            fail("--handover-option needs --handover")
        if takeover_after is not None:
            from ctrlbox.controllers.handover import TimedHandover

            steps = round(takeover_after / task_spec.dt)
            ctrl = TimedHandover(make_controller(expert, ctx), ctrl, steps)
            name = f"{expert}→{name}@{takeover_after:g}s"
        _warn_stabilizer_start(task_spec.name, expert if takeover_after is not None else controller)
        if realtime or getattr(tgt_cls, "paced", False):  # too slow for the period: now, not late
            for note in fit_realtime(ctrl, task_spec.dt):
                err_console.print(note, highlight=False, soft_wrap=True)
        tgt = tgt_cls(
            plant,
            task_spec.dt,
            TargetConfig(seed=seed, options=target_options, task=task_spec.name),
        )
        # A target that starts where it is (a rig) checks the pose against the task's start
        # region, unless something swings up first (a handover's swing-up, --takeover-after).
        region = start_region(task_spec.name)
        require_start = getattr(tgt, "require_start", None)
        swings_up_first = handover is not None or takeover_after is not None
        if region is not None and callable(require_start) and not swings_up_first:
            require_start(task_spec.name, region)
    except (ControllerError, ValueError) as exc:
        fail(str(exc))
    except TargetError as exc:
        fail(f"target {target!r}: {exc}", code=1)

    recorder = None
    recording_failed: list[str] = []
    try:
        if record is not None or spawn:
            from ctrlbox.recording import Recorder

            recorder = Recorder(record, spawn=spawn, params=plant.params, recording_name=name)
    except OSError as exc:
        tgt.close()
        fail(f"cannot record to {record}: {exc}", code=1)

    done = 0

    def on_episode(index: int, episode: EpisodeResult) -> None:
        nonlocal done, recorder
        if recorder is not None:
            try:
                recorder.log_episode(index, episode, recorder.next_step)
            except (OSError, RuntimeError) as exc:  # a full disk: the run goes on, unrecorded
                recording_failed.append(str(exc))
                recorder.discard()
                recorder = None
        done += 1
        set_done(done)

    config = LoopConfig(
        episodes=episodes, batch_size=batch_size, seed=seed, realtime=realtime, horizon=horizon
    )
    terminated_by = exit_on_sigterm()
    try:
        with progress_bar("episodes", episodes) as set_done:
            result = run_loop(
                tgt, ctrl, task_spec, config, on_episode=on_episode, controller_name=name
            )
    except BaseException:
        if recorder is not None:
            with contextlib.suppress(Exception):  # the run's own error is the one to show
                recorder.close()  # keeps what was logged when the run failed
        raise
    finally:
        tgt.close()
    summary = result.summary()
    summary["compute_over_period"] = overrun_share(result)
    # The summary first: whatever happens to the recording, the run's numbers are not lost.
    print_summary(summary, err_console if json_out else make_console())
    slow = overrun_warning(result, ctrl)
    if slow:
        err_console.print(f"[yellow]warning:[/] {slow}", soft_wrap=True)
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")
        sys.stdout.flush()
    for what, path in getattr(tgt, "outputs", lambda: [])():
        err_console.print(f"{what} saved to {path}")
    if recorder is not None:
        from ctrlbox.recording import RecordingError

        try:
            recorder.log_summary(summary)
            recorder.close()
        except (RecordingError, RuntimeError, OSError) as exc:
            recording_failed.append(str(exc))
            recorder.discard()
        else:
            if record is not None:
                err_console.print(f"recording saved to {record}")
    if recording_failed:
        message = recording_failed[-1]
        if "not saved" not in message:
            message = f"recording {record} not saved: {message}; the partial file was removed"
        fail(message, code=1)
    if result.stop_reason == "interrupted":
        raise typer.Exit(143 if terminated_by else 130)
    if result.stop_reason:
        fail(result.stop_reason, code=1)


def _warn_stabilizer_start(task: str, starter: str) -> None:
    """One ``warning:`` line (stderr) when the controller that starts a swing-up episode (the
    swing-up half of ``A+B``) declares ``stabilizer_only``: it cannot swing the pendulum up."""
    from ctrlbox.registry import controller_class

    first = starter.partition("+")[0]
    if task == "swingup" and getattr(controller_class(first), "stabilizer_only", False):
        err_console.print(
            f"[yellow]warning:[/] {first} only holds the pendulum near upright and the {task} "
            "task starts hanging, so it will not swing up: use --task stabilize, or swing up "
            f"first with --handover (-c energy --handover {first})",
            soft_wrap=True,
            highlight=False,
        )


@app.command(
    "eval",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
    epilog="The simulated target's options are flags of eval too, e.g. --sensor-model "
    "--sensor-noise 0.5 (the encoders and the Kalman filter): `ctrlbox controllers` lists them.",
)
def evaluate(
    ctx: typer.Context,
    controller: ControllerName,
    checkpoint: Annotated[
        Path | None, typer.Option(help="Checkpoint folder of a learned controller.")
    ] = None,
    task: Annotated[TaskName, typer.Option(help="Task to evaluate on.")] = TaskName.swingup,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes, simulated in one batch.")] = 30,
    target_return: Annotated[
        float | None, typer.Option(help="Return a learned policy is conditioned on.")
    ] = None,
    handover: Annotated[
        str | None, typer.Option(help="Stabilizer that takes over near upright (e.g. lqr).")
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option("--option", "-o", help="Controller option KEY=VALUE (repeatable)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the start states.")] = 0,
    params: ParamsOption = "paper",
    plant_params: PlantOption = None,
    record: RecordOption = None,
    json_out: JsonSummary = False,
) -> None:
    """Evaluate a controller in simulation, all episodes batched (one forward pass per step).

    The summary and JSON keys are those of `ctrlbox run`.
    Example: ctrlbox eval --controller dlstm --checkpoint runs/dlstm --task stabilize --json
    """
    run(
        ctx,  # its extra arguments: the flags of the task's simulated target (--sensor-model)
        controller=controller,
        task=task,
        handover=handover,
        option=option,
        checkpoint=checkpoint,
        target_return=target_return,
        episodes=episodes,
        batch_size=episodes,
        seed=seed,
        params=params,
        plant_params=plant_params,
        record=record,
        json_out=json_out,
    )


@app.command(
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
    epilog="The target's flags are excite's too (e.g. --target hw --port /dev/ttyACM0), and -o "
    "sets the signal's other options: f_low, f_high, period (chirp, multisine), prbs_bits, "
    "prbs_hold (prbs), stabilizer (upright). `ctrlbox run -c excite` is the same controller.",
)
def excite(
    ctx: typer.Context,
    signal: Annotated[
        str, typer.Option(help="chirp (log sweep), prbs (maximum-length sequence) or multisine.")
    ] = "chirp",
    amplitude: Annotated[float, typer.Option(help="Peak voltage of the signal, V.")] = 1.0,
    duration: Annotated[float, typer.Option(min=0.004, help="Seconds of excitation.")] = 10.0,
    around: Annotated[
        str,
        typer.Option(help="hanging: the signal alone; upright: added to the LQR's command."),
    ] = "hanging",
    target: Annotated[
        str | None, typer.Option(help="Target to excite: sim (default) or hw.")
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option("--option", "-o", help="Signal option KEY=VALUE (repeatable)."),
    ] = None,
    params: ParamsOption = "paper",
    seed: Annotated[int, typer.Option(help="Seed of the start state and sensor noise.")] = 0,
    record: RecordOption = None,
    json_out: JsonSummary = False,
) -> None:
    """Excite the plant with a known voltage signal, for identifying its parameters: the
    `excite` controller through the normal loop (arm limit, zero volts on every exit, the
    recording and, on hw, the .tlog).

    Example: ctrlbox excite --signal prbs --amplitude 0.5 --duration 20 --record excite.rrd
    """
    task = TaskName.stabilize if around == "upright" else TaskName.swingup
    signal_options = [f"signal={signal}", f"amplitude={amplitude!r}", f"around={around}"]
    run(
        ctx,
        controller="excite",
        task=task,
        target=target,
        option=[*signal_options, *(option or [])],
        duration=duration,
        params=params,
        seed=seed,
        record=record,
        json_out=json_out,
    )


# ------------------------------------------------- ctrlbox controllers, ctrlbox replay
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
    from ctrlbox.console import flag_names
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


app.command()(controllers)
app.command()(replay)
app.command()(doctor)
app.command()(identify)


COMMAND_GROUP = "ctrlbox.commands"
__all__ = ["REPLAYER_GROUP", "app", "main"]


def add_plugin_commands(argv: list[str]) -> None:
    """Add the commands that plugins register under the entry-point group ``ctrlbox.commands``.

    A plugin command's module is imported only when that command runs (or for the top-level
    help), so ``ctrlbox run`` never imports ``ctrlbox.hw`` and its pyserial/pymavlink.
    """
    from importlib.metadata import entry_points

    wanted = argv[0] if argv else None
    for ep in entry_points(group=COMMAND_GROUP):
        if wanted in (None, ep.name, "--help") and ep.name not in _registered_commands():
            try:
                loaded = ep.load()
                if isinstance(loaded, typer.Typer):  # a command group: ctrlbox grid run ...
                    app.add_typer(loaded, name=ep.name)
                else:
                    app.command(name=ep.name)(loaded)
            except Exception as exc:  # a broken plugin must not take the core commands down
                err_console.print(f"[yellow]warning:[/] command {ep.name!r} unavailable: {exc}")


def _registered_commands() -> set[str]:
    names = {c.name or c.callback.__name__ for c in app.registered_commands if c.callback}
    return names | {g.name for g in app.registered_groups if g.name}


def _signals() -> None:
    """Ctrl-C (SIGINT) ends every command, and ``kill -USR1 PID`` prints where every thread of
    a hung command is, on stderr.

    SIGINT gets Python's handler even where the parent left it ignored: a process started in the
    background of a non-interactive shell (a CI script, ``cmd &`` in a script) inherits SIGINT
    ignored, and Python then installs none, so ``replay --web`` served on after ``kill -INT``.
    faulthandler writes from the signal handler itself, so SIGUSR1 works while the main thread is
    blocked inside a C or Rust call (a Rerun reader, a solver) that never returns to Python.
    """
    import faulthandler
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)
    if hasattr(signal, "SIGUSR1"):  # not on Windows
        faulthandler.register(signal.SIGUSR1, all_threads=True)


def main() -> None:
    """Entry point of the ``ctrlbox`` console script.

    Click's usage errors (an unknown option, a number out of range, a missing argument) are
    printed in the project's one-line form, ``error: WHAT; see 'ctrlbox CMD --help'``, instead
    of click's three-line usage block; the exit status stays click's 2.
    """
    try:  # typer >= 0.2x carries its own click
        from typer._click import exceptions as click
    except ImportError:  # pragma: no cover - an older typer on click itself
        from click import exceptions as click

    _signals()
    add_plugin_commands(sys.argv[1:])
    try:
        status = app(standalone_mode=False)
    except click.NoArgsIsHelpError as exc:  # `ctrlbox grid`: the group's help, as click does
        exc.show()
        sys.exit(exc.exit_code)
    except click.UsageError as exc:
        ctx = exc.ctx
        where = ctx.command_path if ctx is not None else "ctrlbox"
        message = " ".join(exc.format_message().split()).rstrip(".")
        if message.startswith("No such command") and hasattr(ctx and ctx.command, "list_commands"):
            names = list(ctx.command.list_commands(ctx))
            if ctx.parent is None:  # the top level: plugin commands are loaded only when named
                from importlib.metadata import entry_points

                names += [
                    ep.name for ep in entry_points(group=COMMAND_GROUP) if ep.name not in names
                ]
            message += f" (valid commands: {', '.join(names)})"
        print(f"error: {message}; see '{where} --help'", file=sys.stderr)
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        print(f"error: {' '.join(exc.format_message().split())}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except typer.Abort:  # Ctrl-C outside a command's own handler, or at a prompt
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(status if isinstance(status, int) else 0)
