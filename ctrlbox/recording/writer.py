"""Writing Rerun recordings: the Recorder (entity tree: ctrlbox.recording; the viewer layout:
ctrlbox.recording.layout)."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ctrlbox.model.params import FurutaParams
from ctrlbox.recording.layout import blueprint, phase_rate_scale

if TYPE_CHECKING:
    from ctrlbox.results import EpisodeResult, RunResult

STATE_NAMES = ("theta", "alpha", "theta_dot", "alpha_dot")
MEASURED_NAMES = STATE_NAMES[:2]  # the encoder angles a sensor model reads (/measured/...)
_SERIES_LABELS = ("θ [rad]", "α [rad]", "dθ/dt [rad/s]", "dα/dt [rad/s]")
LOOPBACK = "127.0.0.1"
VIEWER_PORT = 9876
WEB_VIEWER_PORT = 9090  # the web viewer's HTTP port (Rerun's default) while it is free


def wrap_upright(alpha: np.ndarray) -> np.ndarray:
    """``alpha − π`` wrapped to (−π, π]: 0 is upright, ±π is hanging."""
    return -((2 * np.pi - np.asarray(alpha, dtype=float)) % (2 * np.pi) - np.pi)


def _split_at_wraps(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """(N, 2) pieces of the curve (x, y), cut where x jumps by more than π (a wrap)."""
    cuts = np.flatnonzero(np.abs(np.diff(x)) > np.pi) + 1
    pieces = np.split(np.column_stack([x, y]), cuts)
    return [p for p in pieces if len(p) >= 2]


def _quaternions(axis: int, angles: np.ndarray) -> np.ndarray:
    """(T, 4) xyzw quaternions of rotations by ``angles`` about coordinate axis ``axis``."""
    q = np.zeros((len(angles), 4))
    q[:, axis] = np.sin(angles / 2)
    q[:, 3] = np.cos(angles / 2)
    return q


def _reserve_temp(path: Path) -> Path:
    """Create an empty, unused ``.<stem>.<random>.rrd.part`` next to ``path``.

    Not ``tempfile.mkstemp``: its 0600 mode would survive the rename; this one follows the umask.
    """
    while True:
        temp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}.rrd.part")
        try:
            os.close(os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return temp


def _index_columns(steps: Any, nanos: Any, episode: int) -> list[Any]:
    """The ``step``, ``time`` and ``episode`` columns of rows at global ``steps``."""
    import rerun as rr

    steps = np.asarray(steps, dtype=np.int64)
    return [
        rr.TimeColumn("step", sequence=steps),
        # Integer nanoseconds: TimeColumn truncates float seconds * 1e9 (0.012 s → 11999999 ns).
        rr.TimeColumn("time", duration=np.asarray(nanos, dtype=np.int64).astype("timedelta64[ns]")),
        rr.TimeColumn("episode", sequence=np.full(len(steps), episode, dtype=np.int64)),
    ]


class RecordingError(OSError):
    """A recording could not be written (it was discarded: no file under its name)."""


class Recorder:
    """Records a run to an ``.rrd`` file and/or a live viewer.

    The file is written to a hidden temporary file next to ``path``
    (``.<name>.<random>.rrd.part``) and renamed into place by :meth:`close`, so ``path`` either
    does not exist or holds a complete recording. If the process dies, the ``.part`` file is left
    behind: no footer, possibly cut inside a message. Leaving a ``with`` block by an exception
    still closes, i.e. keeps what was logged up to it.

    Parameters
    ----------
    path : the ``.rrd`` file to write (parent folders are created), or None.
    spawn : start a native viewer (gRPC bound to 127.0.0.1) and stream to it.
    params : rig parameters for the 3D geometry and the camera (default: ``FurutaParams()``).
    application_id : Rerun application id (recordings with one id share a blueprint).
    recording_name : shown in the viewer (default: the file name without suffix).
    """

    def __init__(
        self,
        path: str | Path | None = None,
        spawn: bool = False,
        params: FurutaParams | None = None,
        application_id: str = "ctrlbox",
        recording_name: str | None = None,
    ) -> None:
        # A write failure (a full disk) makes Rerun's stream log an ERROR line of its own before
        # close() reports it as one RecordingError line; keep its other warnings. (It stays in
        # this process's environment: viewers started later take it out, see viewer_env.)
        os.environ.setdefault("RUST_LOG", QUIET_STREAM_LOG)
        import rerun as rr

        if path is None and not spawn:
            raise ValueError("Recorder needs a path to save to, spawn=True, or both")
        self.params = params or FurutaParams()
        self.path = Path(path) if path is not None else None
        self.temp_path: Path | None = None
        self.next_step = 0  # step offset for an episode appended after those logged so far
        self._closed = False
        self._rec = rr.RecordingStream(application_id)

        sinks: list[Any] = []
        if self.path is not None:
            if self.path.suffix != ".rrd":
                raise ValueError(f"recording path must end in .rrd, got {self.path}")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.temp_path = _reserve_temp(self.path)
            sinks.append(rr.FileSink(self.temp_path))
        if spawn:
            import rerun_bindings

            # rr.spawn() has no bind option and its viewer listens on 0.0.0.0: pass --bind.
            rerun_bindings.spawn(
                port=VIEWER_PORT,
                executable_path=viewer_executable(),
                extra_args=["--bind", LOOPBACK],
                extra_env=[("RERUN_APP_ONLY", "true")],
            )
            sinks.append(rr.GrpcSink(f"rerun+http://{LOOPBACK}:{VIEWER_PORT}/proxy"))
        self._rec.set_sinks(*sinks)
        name = recording_name or (self.path.stem if self.path is not None else None)
        if name:
            self._rec.send_recording_name(name)
        self._rec.send_blueprint(blueprint(self.params))
        self._log_static()

    # ------------------------------------------------------------------ logging
    def _log_static(self) -> None:
        import rerun as rr

        rec, p = self._rec, self.params
        for group, suffix in (("state", ""), ("estimate", " est")):
            for name, label in zip(STATE_NAMES, _SERIES_LABELS, strict=True):
                label = label.replace(" [", f"{suffix} [")
                rec.log(f"/{group}/{name}", rr.SeriesLines(names=label), static=True)
        for name, label in zip(MEASURED_NAMES, _SERIES_LABELS[:2], strict=True):
            label = label.replace(" [", " measured [")
            rec.log(f"/measured/{name}", rr.SeriesLines(names=label), static=True)
        for path, label in (
            ("/input/command", "command [V]"),
            ("/input/voltage", "applied [V]"),
            ("/reward", "reward"),
            ("/timing/latency_us", "latency [µs]"),
            ("/handover/mode", "mode index"),
        ):
            rec.log(path, rr.SeriesLines(names=label), static=True)

        for name in ("alpha", "theta"):
            rec.log(
                f"/phase/{name}",
                rr.Points2D.from_fields(radii=rr.Radius.ui_points(5.0), colors=[(255, 200, 40)]),
                static=True,
            )
            rec.log(
                f"/phase/{name}/trace",
                rr.LineStrips2D.from_fields(radii=rr.Radius.ui_points(1.0)),
                static=True,
            )

        base = 0.6 * p.Lr  # half-width of the base box, scaled to the rig
        rec.log("/rig", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            "/rig/base",
            rr.Boxes3D(
                centers=[(0, 0, -base - 0.01)],
                half_sizes=[(base, base, base)],
                colors=[(90, 90, 100)],
                fill_mode="solid",
            ),
            static=True,
        )
        rec.log(
            "/rig/shaft", rr.LineStrips3D([[(0, 0, -0.01), (0, 0, 0)]], radii=0.004), static=True
        )
        rec.log(
            "/rig/arm",
            rr.LineStrips3D([[(0, 0, 0), (p.Lr, 0, 0)]], radii=0.005, colors=[(200, 60, 40)]),
            static=True,
        )
        rec.log(
            "/rig/arm/pendulum",
            rr.LineStrips3D([[(0, 0, 0), (0, 0, -p.Lp)]], radii=0.004, colors=[(240, 180, 30)]),
            static=True,
        )

    def log_episode(self, index: int, episode: EpisodeResult, step_offset: int) -> None:
        """Log one episode at once (columnar): row ``i`` is at ``step = step_offset + i``.

        Raises ValueError when the arrays of ``episode`` disagree in length.
        """
        import rerun as rr

        T = episode.steps
        states = np.asarray(episode.states, dtype=float)
        estimates = np.asarray(episode.estimates, dtype=float)
        if states.shape != (T + 1, 4) or estimates.shape != (T, 4):
            raise ValueError(
                f"episode {index}: states {states.shape} and estimates {estimates.shape} must be "
                f"({T + 1}, 4) and ({T}, 4) for {T} actions"
            )
        measured = np.asarray(episode.measured, dtype=float)
        if measured.shape not in ((T, 2), (0, 2)) and measured.size:
            raise ValueError(
                f"episode {index}: measured {measured.shape} must be ({T}, 2) or empty for "
                f"{T} actions"
            )
        for name in ("applied", "rewards", "modes", "latency_us"):
            n = len(getattr(episode, name))
            if n != T and not (name == "latency_us" and n == 0):
                raise ValueError(f"episode {index}: {name} has {n} entries, expected {T}")
        self.next_step = max(self.next_step, step_offset + T)
        if T == 0:
            return
        rec = self._rec
        steps = np.arange(T, dtype=np.int64)
        nanos = np.round(steps * episode.dt * 1e9).astype(np.int64)
        times = _index_columns(step_offset + steps, nanos, index)

        def scalars(path: str, values: np.ndarray) -> None:
            column = rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
            rec.send_columns(path, indexes=times, columns=column, strict=True)

        x = states[:-1]
        for k, name in enumerate(STATE_NAMES):
            scalars(f"/state/{name}", x[:, k])
            scalars(f"/estimate/{name}", estimates[:, k])
        if len(measured) == T:  # what the encoders read (sim with a sensor model)
            for k, name in enumerate(MEASURED_NAMES):
                scalars(f"/measured/{name}", measured[:, k])
        scalars("/input/command", episode.actions)
        scalars("/input/voltage", episode.applied)
        scalars("/reward", episode.rewards)
        scalars("/handover/mode", episode.modes)
        if len(episode.latency_us) == T:
            scalars("/timing/latency_us", episode.latency_us)

        if episode.switches:
            names = episode.mode_names
            switch_steps, texts = [], []
            for step, src, dst in episode.switches:
                src = names[src] if isinstance(src, (int, np.integer)) else src
                dst = names[dst] if isinstance(dst, (int, np.integer)) else dst
                switch_steps.append(step_offset + int(step))
                texts.append(f"{src}→{dst}")
            at = np.clip(np.asarray(switch_steps) - step_offset, 0, T - 1)
            rec.send_columns(
                "/handover/switch",
                indexes=_index_columns(switch_steps, nanos[at], index),
                columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)),
                strict=True,
            )

        w0 = phase_rate_scale(self.params)
        phases = (("alpha", wrap_upright(x[:, 1]), x[:, 3] / w0), ("theta", x[:, 0], x[:, 2] / w0))
        for name, angle, rate in phases:
            rec.send_columns(
                f"/phase/{name}",
                indexes=times,
                columns=rr.Points2D.columns(positions=np.column_stack([angle, rate])),
                strict=True,
            )
            strips = _split_at_wraps(angle, rate)
            if strips:
                rec.send_columns(
                    f"/phase/{name}/trace",
                    indexes=_index_columns([step_offset], [0], index),
                    columns=rr.LineStrips2D.columns(strips=strips).partition([len(strips)]),
                    strict=True,
                )

        rec.send_columns(
            "/rig/arm",
            indexes=times,
            columns=rr.Transform3D.columns(quaternion=_quaternions(2, x[:, 0])),
            strict=True,
        )
        rec.send_columns(
            "/rig/arm/pendulum",
            indexes=times,
            columns=rr.Transform3D.columns(
                translation=np.tile([self.params.Lr, 0.0, 0.0], (T, 1)),
                quaternion=_quaternions(0, x[:, 1]),
            ),
            strict=True,
        )

    def log_summary(self, summary: dict) -> None:
        """Log the run summary (``RunResult.summary()``) as a static markdown table at /summary."""
        import rerun as rr

        def cell(value: Any) -> str:
            text = value if isinstance(value, str) else json.dumps(value, default=str)
            return text.replace("|", "\\|")

        rows = "\n".join(f"| {cell(k)} | {cell(v)} |" for k, v in summary.items())
        text = f"| key | value |\n|---|---|\n{rows}\n"
        self._rec.log(
            "/summary", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True
        )

    def log_run(self, run: RunResult) -> None:
        """Log every episode of ``run`` back to back after those logged so far, then its summary."""
        for i, episode in enumerate(run.episodes):
            self.log_episode(i, episode, self.next_step)
        self.log_summary(run.summary())

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Flush, finish the file (footer), and rename it to ``path``. Idempotent.

        Raises :class:`RecordingError` when the file could not be written (a full disk, say):
        the partial ``.part`` file is removed then, and nothing appears under ``path``.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._rec.flush()
            self._rec.disconnect()  # finalizes the file sink: writes the footer, closes the file
            if self.temp_path is not None and self.path is not None:
                with open(self.temp_path, "rb") as f:
                    os.fsync(f.fileno())
                os.replace(self.temp_path, self.path)
        except (RuntimeError, OSError) as exc:  # Rerun's writer thread reports only "shut down"
            self.discard()
            raise RecordingError(self._why_not_saved(exc)) from None

    def discard(self) -> None:
        """Drop the recording: stop writing and remove the partial file. Never raises."""
        self._closed = True
        with contextlib.suppress(Exception):
            self._rec.disconnect()
        if self.temp_path is not None:
            with contextlib.suppress(OSError):
                self.temp_path.unlink()

    def _why_not_saved(self, exc: Exception) -> str:
        where = self.path.parent if self.path is not None else Path(".")
        try:
            full = shutil.disk_usage(where).free < 1 << 20
        except OSError:
            full = False
        reason = f"the disk holding {where} is full" if full else f"writing it failed ({exc})"
        return (
            f"recording {self.path} not saved: {reason}; the partial file was removed "
            "(free some space or --record elsewhere)"
        )

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# Rust's log filter that a Recorder puts into its process's environment (unless RUST_LOG is set).
QUIET_STREAM_LOG = "warn,re_sdk::recording_stream=off"


def viewer_env() -> dict[str, str]:
    """The environment of a viewer this process starts: its own, less the log filter a Recorder
    left in it. That filter hides the viewer's INFO lines, among them the web viewer's "Hosting a
    web-viewer at ... connect at URL": ``replay --web`` from a process that recorded first (a
    script, the test suite) served its viewer without ever saying where."""
    env = dict(os.environ)
    if env.get("RUST_LOG") == QUIET_STREAM_LOG:
        del env["RUST_LOG"]
    return env


def viewer_executable() -> str:
    """Path of the ``rerun`` viewer binary shipped with rerun-sdk (the one ``rerun_cli`` runs)."""
    import rerun_cli

    if "RERUN_CLI_PATH" in os.environ:
        return os.environ["RERUN_CLI_PATH"]
    here = Path(rerun_cli.__file__).parent
    if sys.platform == "darwin" and (here / "Rerun.app").exists():
        return str(here / "Rerun.app" / "Contents" / "MacOS" / "Rerun")
    return str(here / ("rerun.exe" if sys.platform.startswith("win") else "rerun"))
