"""Commands that ``ctrlbox.hw`` adds to the ``ctrlbox`` CLI.

They are registered through the entry-point group ``ctrlbox.commands`` (``emulate =
"ctrlbox.hw.commands:emulate"``) and imported only when they run, so this module imports nothing
heavy at its top: the emulator, the plant and pymavlink load inside the command.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from ctrlbox.hw.emulator_config import DEFAULT_WATCHDOG_MS
from ctrlbox.model.params import PARAMS_HELP


class McuBoard(StrEnum):
    rig = "rig"
    qube = "qube"


class InitialState(StrEnum):
    hanging = "hanging"
    upright = "upright"


def emulate(
    link: Annotated[
        Path | None,
        typer.Option(
            "--link", metavar="PATH", help="Also make PATH a symlink to the pty (e.g. ./rig)."
        ),
    ] = None,
    rate: Annotated[float, typer.Option("--rate", metavar="HZ", help="State rate, Hz.")] = 250.0,
    drop: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Probability that a state is not sent.")
    ] = 0.0,
    corrupt: Annotated[
        float,
        typer.Option(min=0.0, max=1.0, help="Probability that a frame gets one byte flipped."),
    ] = 0.0,
    delay_ms: Annotated[
        float, typer.Option("--delay-ms", help="Send each state this many ms after sampling it.")
    ] = 0.0,
    disconnect_after: Annotated[
        float | None,
        typer.Option(
            "--disconnect-after", metavar="S", help="Close the port and exit after S seconds."
        ),
    ] = None,
    watchdog_ms: Annotated[
        int, typer.Option("--watchdog-ms", help="Zero the motor after this long without commands.")
    ] = DEFAULT_WATCHDOG_MS,
    initial: Annotated[
        InitialState, typer.Option(help="Start hanging or upright (at rest, arm at 0).")
    ] = InitialState.hanging,
    alpha_offset: Annotated[
        float, typer.Option(help="Added to the initial pendulum angle, rad.")
    ] = 0.0,
    keep_state: Annotated[
        bool,
        typer.Option(
            "--keep-state",
            help="A new host connection finds the pendulum where the last host left it (default: "
            "each new connection starts from --initial, a fresh episode per run).",
        ),
    ] = False,
    voltage_limit: Annotated[
        float, typer.Option(help="The device clamps commands to +-this, V.")
    ] = 5.0,
    params: Annotated[
        str,
        typer.Option(help=PARAMS_HELP),
    ] = ("paper"),
    counts_per_rev: Annotated[
        int,
        typer.Option(
            "--counts-per-rev",
            metavar="N",
            help="Encoder counts per revolution of both joints (a Qube-Servo 2: 2048).",
        ),
    ] = 2048,
    seed: Annotated[int | None, typer.Option(help="Seed of the fault injection.")] = None,
    command_log: Annotated[
        Path | None,
        typer.Option(help="Append one CSV line per command, disable, fault and watchdog event."),
    ] = None,
    mcu: Annotated[
        bool,
        typer.Option(
            "--mcu",
            help="Run the reference firmware (hw/firmware) in simavr instead of the Python "
            "emulator; it is built first if needed (avr-gcc, libsimavr). --watchdog-ms, --rate "
            "and --voltage-limit become its build settings; the log has rx and output events.",
        ),
    ] = False,
    mcu_board: Annotated[
        McuBoard | None,
        typer.Option(
            "--mcu-board",
            help="With --mcu: the firmware's board profile, rig (encoders and a PWM driver) or "
            "qube (a Qube-Servo 2 over SPI, the frame of Quanser's Arduino examples).",
        ),
    ] = None,
    mcu_stats: Annotated[
        Path | None,
        typer.Option(
            "--mcu-stats",
            metavar="JSON",
            help="With --mcu: write the bench's and the firmware's counters here (each second).",
        ),
    ] = None,
) -> None:
    """Emulate a Furuta rig behind a pseudo-terminal: dry-run the hardware path without a rig.

    Prints where it listens on stdout, then serves until Ctrl-C, SIGTERM or --disconnect-after.
    Each new host connection starts from --initial (a fresh episode per run) and says so in one
    line on stderr; --keep-state leaves the pendulum where the last host left it.

    Example: ctrlbox emulate --link rig --initial upright --drop 0.01
    """
    import signal

    from ctrlbox.console import fail
    from ctrlbox.hw.emulator import Emulator, EmulatorConfig

    if mcu:
        if counts_per_rev != 2048:
            fail(
                "--counts-per-rev is not available with --mcu: the firmware's board profile "
                "sets its encoders (--mcu-board)"
            )
        faults = {"--drop": drop, "--corrupt": corrupt, "--delay-ms": delay_ms, "--seed": seed}
        for flag, value in faults.items():
            if value:
                fail(
                    f"{flag} is not available with --mcu: the firmware injects no faults "
                    "(leave it out, or run the Python emulator without --mcu)"
                )
        if not keep_state:  # the bench's plant runs on from power-up, as a rig nobody resets
            typer.echo(
                "note: the simavr bench keeps the pendulum's state across host connections: "
                "restart `ctrlbox emulate --mcu` for a fresh episode",
                err=True,
            )
        _run_mcu_bench(
            link=link,
            rate=rate,
            watchdog_ms=watchdog_ms,
            voltage_limit=voltage_limit,
            initial=initial.value,
            alpha_offset=alpha_offset,
            params=params,
            command_log=command_log,
            stats=mcu_stats,
            duration=disconnect_after,
            board=(mcu_board or McuBoard.rig).value,
        )
    if mcu_stats is not None or mcu_board is not None:
        fail("--mcu-stats and --mcu-board go with --mcu")

    try:
        config = EmulatorConfig(
            rate_hz=rate,
            drop=drop,
            corrupt=corrupt,
            delay_ms=delay_ms,
            disconnect_after=disconnect_after,
            watchdog_ms=watchdog_ms,
            initial=initial.value,
            alpha_offset=alpha_offset,
            voltage_limit=voltage_limit,
            counts_per_rev=counts_per_rev,
            seed=seed,
            params=params,
        )
        emulator = Emulator(
            config,
            link_path=link,
            command_log=command_log,
            keep_state=keep_state,
            notify=lambda line: typer.echo(line, err=True),
        )
        port = emulator.start()
    except (ValueError, FileExistsError) as exc:
        fail(_as_flags(str(exc)))
    except OSError as exc:
        fail(f"cannot start the emulator: {exc}", code=1)

    def request_stop(signum: int, frame: object) -> None:
        emulator.stop()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    where = f"listening on {port}" + (f" (link {link})" if link is not None else "")
    typer.echo(where)  # echo flushes: a parent process waits for this line
    try:
        stats = emulator.serve_forever()
    finally:
        emulator.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if emulator.stop_reason == "disconnected":
        typer.echo(f"disconnected after {disconnect_after:g} s, as a pulled cable", err=True)
    s = stats.summary()
    late = s["lateness_us"]
    typer.echo(
        f"emulator: {s['ticks']} ticks, {s['states_sent']} states sent "
        f"({s['states_dropped']} dropped, {s['states_stale']} stale, {s['frames_corrupted']} "
        f"frames corrupted, {s['frames_lost']} lost), {s['missed_ticks']} missed ticks, "
        f"tick lateness p50 {late['p50']:.0f} / p99 {late['p99']:.0f} / max {late['max']:.0f} µs, "
        f"{s['commands']} commands ({s['bad_commands']} refused), "
        f"{s['watchdog_trips']} watchdog trips, {s['backlog_flushes']} backlog flushes",
        err=True,
    )


# EmulatorConfig's field names as this command's options, for its error messages.
_FLAGS = {
    "rate_hz": "--rate",
    "delay_ms": "--delay-ms",
    "disconnect_after": "--disconnect-after",
    "watchdog_ms": "--watchdog-ms",
    "voltage_limit": "--voltage-limit",
    "drop": "--drop",
    "corrupt": "--corrupt",
    "alpha_offset": "--alpha-offset",
    "counts_per_rev": "--counts-per-rev",
}


def _as_flags(message: str) -> str:
    parts = message.split("; ")
    for i, part in enumerate(parts):
        name = part.split(" ", 1)[0]
        if name in _FLAGS:
            parts[i] = _FLAGS[name] + part[len(name) :]
    return "; ".join(parts)


# ---------------------------------------------------------------------------- --mcu
FIRMWARE_DIR = Path(__file__).resolve().parent / "firmware"
# sim/plant.h's fields, in FurutaParams' names
PLANT_FIELDS = (
    *("g", "Rm", "km", "Dr", "Dp", "Mp", "Lp", "Lr", "Jr", "Jp"),
    *("Cr", "Cp", "coulomb_speed"),
)


def build_firmware(settings: dict[str, str], targets: tuple[str, ...] = ("firmware", "bench")):
    """Build the firmware and the bench for these build settings; return their build folder.

    Each set of settings has its own folder under ``hw/firmware/build``, so switching between
    them does not rebuild. Raises RuntimeError with one line (what failed, what to do).
    """
    import subprocess
    import sys

    from ctrlbox.children import dying_with_parent

    if not (FIRMWARE_DIR / "Makefile").exists():
        raise RuntimeError(
            "--mcu needs the firmware sources (hw/firmware of a ctrlbox clone), and this "
            "installation has none"
        )
    tools = subprocess.run(
        dying_with_parent(
            ["make", "-s", "--no-print-directory", "-C", str(FIRMWARE_DIR), "tools-ok"]
        ),
        capture_output=True,
        text=True,
    )
    if tools.returncode != 0:
        missing = (tools.stdout.strip() or tools.stderr.strip() or "make failed").splitlines()[-1]
        raise RuntimeError(
            f"cannot build the firmware ({missing}): install gcc-avr avr-libc libsimavr-dev "
            "libelf-dev pkg-config (as root: make -C hw/firmware deps)"
        )
    tag = "-".join(f"{k.lower()}{v}" for k, v in sorted(settings.items()))
    build = f"build/emulate-{tag}"
    # mavgen runs in this Python: it has pymavlink, whichever environment ctrlbox runs from.
    args = [f"{k}={v}" for k, v in settings.items()] + [f"MAVGEN_PYTHON={sys.executable}"]
    done = subprocess.run(  # make (not its compilers) dies with emulate
        dying_with_parent(
            [
                "make",
                "-s",
                "--no-print-directory",
                "-C",
                str(FIRMWARE_DIR),
                f"BUILD={build}",
                *args,
                *targets,
            ]
        ),
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        lines = (done.stderr.strip() or done.stdout.strip() or "no output").splitlines()
        raise RuntimeError(f"building the firmware failed: {lines[-1]} (make -C hw/firmware)")
    return FIRMWARE_DIR / build


def _run_mcu_bench(
    *,
    link: Path | None,
    rate: float,
    watchdog_ms: int,
    voltage_limit: float,
    initial: str,
    alpha_offset: float,
    params: str,
    command_log: Path | None,
    stats: Path | None,
    duration: float | None,
    board: str,
):
    """Build what is missing and run the bench (hw/firmware/sim/bench.c) as a child, to its end.

    The bench prints the "listening on" line itself. It runs in its own process group and dies
    with this process (ctrlbox.children): SIGINT and SIGTERM here are passed on to it (it writes
    its stats, removes the link and prints its summary), and if this process is killed outright
    (SIGKILL) the kernel sends the bench SIGTERM. This command exits with the bench's status.
    """
    import json
    import math
    import sys

    from ctrlbox.console import fail
    from ctrlbox.hw.emulator import held_by_emulator
    from ctrlbox.model.params import FurutaParams

    if not (rate == int(rate) and 31 <= rate <= 10000):
        fail(f"--rate must be a whole number of Hz in [31, 10000] with --mcu, got {rate:g}")
    if not 1 <= watchdog_ms <= 65535:
        fail(f"--watchdog-ms must be in [1, 65535], got {watchdog_ms}")
    if not (0 < voltage_limit < math.inf):
        fail(f"--voltage-limit must be > 0 V, got {voltage_limit!r}")
    if not math.isfinite(alpha_offset) or (duration is not None and not 0 < duration < math.inf):
        fail("--alpha-offset must be finite and --disconnect-after > 0 s")
    try:
        plant = FurutaParams.preset(params)
    except ValueError as exc:
        fail(str(exc))
    if link is not None and link.exists() and not link.is_symlink():
        fail(f"{link} exists and is not a symlink; refusing to replace it (choose another --link)")
    if link is not None and link.is_symlink() and held_by_emulator(link):
        fail(f"{link} is the link of a running emulator: stop that one first, or choose another")
    settings = {
        "RATE_HZ": str(int(rate)),
        "WATCHDOG_MS": str(watchdog_ms),
        "VOLTAGE_LIMIT": repr(float(voltage_limit)),
        "BOARD": board,
    }
    try:
        build = build_firmware(settings)
        config = json.loads((build / "config.json").read_text())
    except (RuntimeError, OSError, ValueError) as exc:
        fail(str(exc), code=1)
    if voltage_limit > config["supply_v"]:
        typer.echo(
            f"note: --voltage-limit {voltage_limit:g} V is above the driver's supply "
            f"({config['supply_v']:g} V): full duty is the most the bench applies",
            err=True,
        )
    bench = str(build / "bench")
    argv = [bench, "--elf", str(build / "furuta.elf"), "--initial", initial]
    argv += ["--alpha-offset", repr(alpha_offset), "--rate", str(int(rate))]
    argv += ["--supply", repr(float(config["supply_v"]))]
    argv += ["--counts-per-rev", str(config["counts_per_rev"]), "--board", config["board"]]
    for name in PLANT_FIELDS:  # FurutaParams is the one source of the plant's parameters
        argv += ["-p", f"{name}={float(getattr(plant, name))!r}"]
    if link is not None:
        argv += ["--link", str(link)]
    if command_log is not None:
        argv += ["--log", str(command_log)]
    if stats is not None:
        argv += ["--stats", str(stats)]
    if duration is not None:
        argv += ["--duration", repr(float(duration))]
    sys.stdout.flush()
    sys.stderr.flush()
    from ctrlbox.children import Child, exit_status

    try:
        bench_process = Child(argv)
    except OSError as exc:
        fail(f"cannot start the bench {bench}: {exc}", code=1)
    restore = bench_process.forward_signals()
    try:
        code = bench_process.wait()
    finally:
        bench_process.stop()  # on any way out of here: no bench left behind
        restore()
    raise typer.Exit(exit_status(code))
