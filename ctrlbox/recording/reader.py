"""Reading Rerun recordings back (RrdReader), checking them, and replaying them in the viewer."""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.recording.writer import LOOPBACK, WEB_VIEWER_PORT, viewer_env, viewer_executable


def _rrd_version(path: Path) -> tuple[int, int] | None:
    """(major, minor) of the Rerun that wrote ``path``, from its header, or None if unknown."""
    with open(path, "rb") as f:
        head = f.read(8)
    if len(head) < 8 or head[:4] != b"RRF2":
        return None
    return head[4], head[5]


def check_recording(path: str | Path) -> None:
    """Raise ValueError unless ``path`` is a complete, readable ``.rrd`` of this Rerun version.

    Every chunk is decoded, so a file cut inside a message is refused. A file without a footer
    (an unfinished ``.part``, or written with ``write_footer=False``) is accepted if it decodes.
    """
    import rerun

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no recording at {path}")
    version = _rrd_version(path)
    ours = tuple(int(v) for v in rerun.__version__.split(".")[:2])
    if version is not None and version != ours:
        raise ValueError(
            f"{path} was written by Rerun {version[0]}.{version[1]}, this is {rerun.__version__}: "
            "a viewer reads only its own version (try `rerun rrd migrate`)"
        )
    read_chunks(path)


def read_chunks(path: str | Path, **filters: Any) -> list[Any]:
    """Chunks of the first recording in ``path`` passing ``filters``; ValueError if corrupt."""
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = RrdReader(path)
            if not reader.recordings():
                raise ValueError("it holds no recording")
            stream = reader.stream()
            if filters:
                stream = stream.filter(**filters)
            return list(stream)
    except (RuntimeError, ValueError, OSError) as err:
        raise ValueError(f"{path} is not a readable Rerun recording (.rrd): {err}") from err


def read_component(path: str | Path, entity: str, component: str) -> tuple[np.ndarray, Any]:
    """(steps, one arrow list per row) of ``component`` at ``entity``, sorted by ``step``."""
    import pyarrow as pa

    chunks = read_chunks(path, content=entity, has_timeline="step", components=component)
    if not chunks:
        raise ValueError(f"{path} has no {component} at {entity} on the step timeline")
    batches = [c.to_record_batch() for c in chunks]
    steps = np.concatenate([b.column("step").to_numpy() for b in batches])
    rows = pa.concat_arrays([b.column(component) for b in batches])
    order = np.argsort(steps, kind="stable")
    return steps[order], rows.take(pa.array(order))


def read_scalars(path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of the Scalars at ``entity`` (e.g. ``"/state/alpha"``), sorted by step.

    Values are float64, exactly as logged. Raises ValueError for an unreadable file or an entity
    without scalars.
    """
    import pyarrow.compute as pc

    steps, rows = read_component(path, entity, "Scalars:scalars")
    lengths = pc.list_value_length(rows).to_numpy(zero_copy_only=False)
    if np.any(lengths != 1):
        raise ValueError(f"{entity}: expected one scalar per row, got {sorted(set(lengths))}")
    return steps, pc.list_flatten(rows).to_numpy(zero_copy_only=False).astype(np.float64)


def read_scalar_rows(path: str | Path, entity: str) -> dict[str, np.ndarray]:
    """The Scalars at ``entity`` with their three timelines, sorted by step: a dict of ``step``
    (int64), ``time`` (float64 seconds within the episode), ``episode`` (int64) and ``value``
    (float64, as logged). ValueError as :func:`read_scalars`."""
    import pyarrow as pa
    import pyarrow.compute as pc

    chunks = read_chunks(path, content=entity, has_timeline="step", components="Scalars:scalars")
    if not chunks:
        raise ValueError(f"{path} has no Scalars:scalars at {entity} on the step timeline")
    batches = [c.to_record_batch() for c in chunks]
    for name in ("time", "episode"):
        if any(name not in b.schema.names for b in batches):
            raise ValueError(f"{path}: {entity} is not on the {name} timeline")

    def column(name: str) -> np.ndarray:
        arrays = [b.column(name) for b in batches]
        if name == "time":  # duration[ns]
            arrays = [a.cast(pa.int64()) for a in arrays]
        return np.concatenate([a.to_numpy(zero_copy_only=False) for a in arrays])

    rows = pa.concat_arrays([b.column("Scalars:scalars") for b in batches])
    lengths = pc.list_value_length(rows).to_numpy(zero_copy_only=False)
    if np.any(lengths != 1):
        raise ValueError(f"{entity}: expected one scalar per row, got {sorted(set(lengths))}")
    steps = column("step")
    order = np.argsort(steps, kind="stable")
    values = pc.list_flatten(rows).to_numpy(zero_copy_only=False).astype(np.float64)
    return {
        "step": steps[order].astype(np.int64),
        "time": column("time")[order].astype(np.float64) * 1e-9,
        "episode": column("episode")[order].astype(np.int64),
        "value": values[order],
    }


def read_summary(path: str | Path) -> dict[str, str]:
    """The run summary at ``/summary`` (the markdown table :meth:`Recorder.log_summary` wrote) as
    key -> value text; empty when the recording has none."""
    chunks = read_chunks(path, content="/summary", components="TextDocument:text")
    texts = [
        t
        for c in chunks
        for row in c.to_record_batch().column("TextDocument:text").to_pylist()
        for t in (row or [])
    ]
    out: dict[str, str] = {}
    for line in (texts[-1] if texts else "").splitlines()[2:]:  # after the header and its rule
        cells = [c.strip().replace("\\|", "|") for c in line.strip().strip("|").split(" | ")]
        if len(cells) == 2:
            out[cells[0]] = cells[1]
    return out


def read_text_log(path: str | Path, entity: str = "/handover/switch") -> list[tuple[int, str]]:
    """(step, text) of every TextLog row at ``entity``, sorted by step."""
    steps, rows = read_component(path, entity, "TextLog:text")
    return [(int(s), texts[0]) for s, texts in zip(steps, rows.to_pylist(), strict=True)]


# ---------------------------------------------------------------------- replay
SCREENSHOT_SIZE = "1600x900"  # logical points: room for the blueprint's nine panels
SCREENSHOT_TIMEOUT_S = 180.0
SCREENSHOT_MAX_FRAMES = 20  # screenshots taken until two in a row are the same ...
SCREENSHOT_SETTLE_S = 6.0  # ... and the viewer's start-up notices (~5 s) have gone
VULKAN_HINT = (
    " (a Vulkan driver is needed: e.g. Debian's mesa-vulkan-drivers and libvulkan1; without one,"
    " --plot PATH.png draws the recording with matplotlib)"
)


class ReplayError(RuntimeError):
    """The recording cannot be shown here (no display, no renderer): the message says what to do."""


def has_display() -> bool:
    """Whether a native window can open: a display server on Linux; always elsewhere."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


NO_DISPLAY = (
    "no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the native viewer cannot open: "
    "use --web (the web viewer on 127.0.0.1; from another machine through `ssh -L`), "
    "--save PATH.rrd (a recording to open elsewhere), --screenshot PATH.png (a picture of it), "
    "or --plot PATH.png (a matplotlib figure of it, no GPU needed)"
)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind((LOOPBACK, 0))
        return int(sock.getsockname()[1])


def writable_output(out: str | Path) -> Path:
    """``out`` as a Path once its folder exists (made if need be); ReplayError saying why not."""
    out = Path(out)
    parent = out.parent
    for folder in (parent, *parent.parents):
        if folder.exists():
            if not folder.is_dir():
                raise ReplayError(f"cannot write {out}: {folder} is a file, not a folder")
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReplayError(f"cannot write {out}: {exc.strerror or exc}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ReplayError(f"cannot write {out}: {parent} is not writable (choose another folder)")
    return out


def _viewer_message(log: Any) -> str:
    """The telling line of a viewer's stderr: its panic's message, else its last line."""
    log.seek(0)
    lines = [line.strip() for line in log.read().splitlines() if line.strip()]
    for line in lines:
        if "panicked at" in line:
            return line.split("panicked at", 1)[1].strip(" :'")
    return lines[-1] if lines else "no message"


def render_screenshot(
    path: str | Path, out: str | Path, timeout: float = SCREENSHOT_TIMEOUT_S
) -> int:
    """Render the laid-out recording ``path`` headless to the PNG ``out``, the time cursor on its
    last step; return the step the viewer reports its cursor at.

    The headless viewer (Vulkan; Mesa's software driver is enough) is driven over its control
    API (``rerun.experimental.ViewerClient``) rather than with ``--screenshot-to``, which shoots
    after a fixed number of frames: on a busy machine that was before the data had arrived (empty
    plots at ±1, the cursor near the start). Here the viewer loads the file, the cursor is put on
    the last step and paused, and screenshots are taken until two in a row are the same (the
    plots have settled on their ranges) and ``SCREENSHOT_SETTLE_S`` have passed since the viewer
    started (its notices, which cover the top right corner, have gone), at most
    ``SCREENSHOT_MAX_FRAMES``. ``out`` is written atomically. Raises :class:`ReplayError` when it
    cannot render or write.
    """
    import subprocess
    import tempfile
    import time

    from rerun.experimental import ViewerClient

    from ctrlbox.atomic import write_bytes
    from ctrlbox.children import dying_with_parent  # the viewer dies with replay, even of SIGKILL

    out = writable_output(out)
    port = _free_port()
    command = [viewer_executable(), str(path), "--bind", LOOPBACK, "--port", str(port)]
    command += ["--headless", "--renderer", "vulkan", "--window-size", SCREENSHOT_SIZE]
    command += ["--hide-welcome-screen"]
    api_errors = (ConnectionError, RuntimeError, OSError)
    started = time.monotonic()
    deadline = started + timeout
    with (
        tempfile.TemporaryDirectory(prefix="ctrlbox-shot-") as tmp,
        tempfile.TemporaryFile("w+") as log,
    ):
        viewer = subprocess.Popen(
            dying_with_parent(command),
            stdout=subprocess.DEVNULL,
            stderr=log,
            stdin=subprocess.DEVNULL,
            env={**viewer_env(), "NO_COLOR": "1"},
        )

        def failed(exc: Exception | None = None) -> ReplayError:
            with contextlib.suppress(subprocess.TimeoutExpired):
                viewer.wait(timeout=5)  # a viewer that crashed: its last words, its status
            why = _viewer_message(log)
            if viewer.poll() is not None:
                what = f"it exited with status {viewer.returncode}: {why}{VULKAN_HINT}"
            else:
                what = f"its control API failed ({exc}): {why}"
            return ReplayError(f"the headless viewer could not render {path}: {what}")

        def wait(what: str) -> None:
            if viewer.poll() is not None:
                raise failed()
            if time.monotonic() > deadline:
                raise ReplayError(
                    f"the headless viewer took over {timeout:g} s to render {path} ({what})"
                )
            time.sleep(0.1)

        try:
            client = None
            while client is None:
                try:
                    client = ViewerClient(f"rerun+http://{LOOPBACK}:{port}/proxy")
                except api_errors:
                    wait("starting")
            while True:  # loaded: nothing loading, and the recording has its step timeline
                try:
                    state = client.get_state()
                except api_errors as exc:
                    raise failed(exc) from None
                ends = [
                    t.end
                    for r in state.recordings
                    for t in r.timelines
                    if t.name == "step" and t.end is not None
                ]
                if ends and not state.loading:
                    break
                wait("loading")
            last = max(ends)
            previous = image = None
            try:
                client.set_time("step", sequence=last, play_state="paused")
                for frame in range(SCREENSHOT_MAX_FRAMES):
                    shot = Path(tmp) / f"frame{frame}.png"
                    client.save_screenshot(str(shot))
                    image = shot.read_bytes()
                    now = time.monotonic()
                    if (image == previous and now - started >= SCREENSHOT_SETTLE_S) or (
                        now > deadline
                    ):
                        break
                    previous = image
                    time.sleep(0.5)
                cursor = [
                    r.current_time
                    for r in client.get_state().recordings
                    if r.current_timeline == "step" and r.current_time is not None
                ]
            except api_errors as exc:
                raise failed(exc) from None
        finally:
            if viewer.poll() is None:
                viewer.terminate()
                try:
                    viewer.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    viewer.kill()
                    viewer.wait()
    try:
        write_bytes(out, image)
    except OSError as exc:
        raise ReplayError(f"cannot write {out}: {exc.strerror or exc}") from None
    return int(cursor[0]) if cursor else last


def replay(
    path: str | Path,
    web: bool = False,
    save: str | Path | None = None,
    screenshot: str | Path | None = None,
) -> None:
    """Show a recording: the native viewer, the web viewer, a saved copy or a screenshot.

    Parameters
    ----------
    path : the ``.rrd`` to show.
    web : serve the web viewer on 127.0.0.1 (blocks until Ctrl-C).
    save : copy the recording there (atomically) instead of opening a viewer; a replayer of
        another format (``.tlog``) converts into ``path`` first, so this saves the conversion.
    screenshot : render the laid-out recording headless (Vulkan; Mesa's software driver is
        enough) to this ``.png``, the time cursor on the last step (:func:`render_screenshot`),
        and return.

    Without any of them the native viewer opens (its gRPC server bound to 127.0.0.1) and this
    blocks until it is closed. Raises ValueError for a missing or unreadable file,
    :class:`ReplayError` when it cannot be shown here.
    """
    import subprocess

    from ctrlbox.atomic import write_bytes
    from ctrlbox.children import dying_with_parent  # the viewer dies with replay, even of SIGKILL

    check_recording(path)
    if save is not None:
        write_bytes(save, Path(path).read_bytes())
        return
    if screenshot is not None:
        render_screenshot(path, screenshot)
        return
    # The native viewer hosts a gRPC server, by default on 0.0.0.0:9876: keep it on loopback, and
    # on a free port when another viewer holds 9876.
    command = [viewer_executable(), str(path), "--bind", LOOPBACK, "--port", "auto"]
    if web:  # its HTTP server too: on 9090 while that is free, else on a free port
        command += ["--web-viewer", "--web-viewer-port", str(web_viewer_port())]
    elif not has_display():
        raise ReplayError(NO_DISPLAY)
    # Its own process group, so whatever the viewer starts goes with it.
    viewer = subprocess.Popen(dying_with_parent(command), process_group=0, env=viewer_env())
    try:
        code = viewer.wait()
    except KeyboardInterrupt:  # the viewer got the terminal's Ctrl-C too
        code = 130
    finally:
        _stop_group(viewer)  # SIGTERM to us, or an error: no server left behind
    if code not in (0, 130):
        raise ReplayError(f"the Rerun viewer exited with status {code}")


def web_viewer_port(preferred: int = WEB_VIEWER_PORT) -> int:
    """``preferred`` if nothing listens on it on loopback, else a free port the system picks.

    Rerun's web viewer takes 9090 by default and exits when another server holds it (a second
    ``replay --web``, another program); its gRPC port has ``--port auto``, this is the same for
    the HTTP one.
    """
    import socket

    for port in (preferred, 0):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((LOOPBACK, port))
            except OSError:
                continue
            return int(probe.getsockname()[1])
    raise ReplayError(f"no free port on {LOOPBACK} for the web viewer")


def _stop_group(proc: Any, grace: float = 10.0) -> None:
    """SIGTERM to ``proc``'s process group (its own, see ``process_group=0``), SIGKILL after
    ``grace`` seconds; a group already gone is fine."""
    import signal
    import time

    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            break  # nothing left in the group
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if proc.poll() is not None and not _group_alive(proc.pid):
                return
            time.sleep(0.05)
    proc.poll()


def _group_alive(pgid: int) -> bool:
    """Whether a process of group ``pgid`` still runs. A zombie does not count: a child the
    viewer left (its browser launcher) stays one where nothing reaps orphans (PID 1 of a
    container), and the group would look alive until SIGKILL and its grace ran out."""
    from ctrlbox.children import live_processes

    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    if not os.path.isdir("/proc"):  # no /proc: the signal's answer is all there is
        return True
    return any(group == pgid for _, group, _ in live_processes().values())
