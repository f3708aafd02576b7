"""The web viewer in a real browser: `ctrlbox replay --web` served to headless Chromium.

The screenshot must show the recording laid out by its blueprint (its coloured time series and
phase portraits), not a browser error page (white, grey text) or a viewer still loading.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import re
import select
import signal
import subprocess
import time
import urllib.request

import numpy as np
import pytest
import viewer_deps
from clitools import ctrlbox, ctrlbox_command, read_until

CHROMIUM = viewer_deps.chromium_binary()


def _url(proc: subprocess.Popen, timeout: float = 120) -> str:
    """The web viewer's URL, from Rerun's log line "Hosting a web-viewer at ... connect at URL"."""
    started = time.monotonic()
    url, seen = read_until(proc, r"connect at (http://127\.0\.0\.1:\d+\S*)", timeout)
    if url:
        return url
    waited = time.monotonic() - started
    raise AssertionError(
        f"no web viewer URL after {waited:.1f} s, replay's status {proc.poll()}: {seen}"
        + _where(proc)
    )


def _where(proc: subprocess.Popen) -> str:
    """What a silent replay is doing: its process group (ps) and its threads' stacks (SIGUSR1,
    ctrlbox.cli._signals), for the failure message."""
    if proc.poll() is not None:
        return ""
    group = subprocess.run(
        ["ps", "-o", "pid,ppid,stat,wchan:24,etime,args", "-g", str(proc.pid)],
        capture_output=True, text=True,
    ).stdout  # fmt: skip
    os.kill(proc.pid, signal.SIGUSR1)
    stacks = ""
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        if select.select([proc.stderr], [], [], 0.5)[0]:
            stacks += os.read(proc.stderr.fileno(), 65536).decode(errors="replace")
    return f"\nprocess group:\n{group}\nstacks of replay (SIGUSR1):\n{stacks}"


class Chromium:
    """Headless Chromium driven over the DevTools protocol: a screenshot needs the WebAssembly
    viewer to have started, which a plain ``--screenshot`` (taken at the page's load) misses."""

    def __init__(self, profile) -> None:
        self.proc = subprocess.Popen(
            [
                CHROMIUM, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
                "--window-size=1600,900", "--remote-debugging-port=0",
                f"--user-data-dir={profile}", "about:blank",
            ],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        port = None
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            found = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            port = found.group(1) if found else None
        assert port, "Chromium did not start its DevTools server"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        from websockets.sync.client import connect

        self._connection = connect(page["webSocketDebuggerUrl"], max_size=None)
        self.ws = self._connection.__enter__()  # the client wants to be entered as a context
        self.next_id = 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv(timeout=60))
            if reply.get("id") == self.next_id:
                return reply.get("result", {})

    def screenshot(self) -> np.ndarray | None:
        """The page as RGB, or None while it cannot be captured (in the middle of navigating)."""
        from PIL import Image

        data = self.call("Page.captureScreenshot", format="png").get("data")
        if data is None:
            return None
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"), float)

    def close(self) -> None:
        self._connection.__exit__(None, None, None)
        self.proc.terminate()
        self.proc.wait(timeout=20)


def shows_a_recording(image: np.ndarray | None) -> bool:
    """The laid-out recording: coloured series and phase portraits over many distinct colours.

    Chromium's error page is white and grey, the viewer's loading screen dark and colourless.
    """
    if image is None:
        return False
    spread = image.max(axis=2) - image.min(axis=2)
    colours = len(np.unique(image.astype(np.uint8).reshape(-1, 3), axis=0))
    return (spread > 80).mean() > 0.002 and colours > 500


def web_replay(rrd, **env: str) -> subprocess.Popen:
    """``ctrlbox replay RRD --web`` in a session of its own, without a display, and with SIGINT
    ignored, as a CI script's background job starts it (Ctrl-C must end it still: replay used to
    serve on until SIGKILL there). NO_COLOR: Rerun's log lines without escape codes, so the URL is
    plain to find; BROWSER=true: Rerun's attempt to open a browser does nothing."""
    base = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.Popen(
        ["sh", "-c", 'trap "" INT; exec "$@"', "sh", *ctrlbox_command("replay", str(rrd), "--web")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**base, "NO_COLOR": "1", "BROWSER": "true", **env},
    )  # fmt: skip


def end_web_replay(server: subprocess.Popen) -> str:
    """Ctrl-C to the replay's group (a replay that ended already is fine); its stderr. A viewer
    that outlives Ctrl-C by 20 s is killed and fails the test."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(server.pid, signal.SIGINT)
    try:
        return server.communicate(timeout=20)[1]
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.communicate()
        raise AssertionError("replay --web did not end on Ctrl-C within 20 s") from None


def test_replay_web_says_where_it_serves_after_a_recording_in_the_calling_process(tmp_path):
    """A process that recorded (a Recorder: a script, the test suite itself) has Rust's log
    filter ``warn,...`` in its environment; a ``replay --web`` it starts used to hand it on to the
    viewer, which then served without printing its URL (an INFO line): the suite's only failure
    for two sessions, as the earlier tests record in-process."""
    from ctrlbox.recording.writer import QUIET_STREAM_LOG

    rrd = tmp_path / "run.rrd"
    p = ctrlbox("run", "-c", "lqr", "--duration", "0.2", "--record", str(rrd))
    assert p.returncode == 0, p.stderr
    server = web_replay(rrd, RUST_LOG=QUIET_STREAM_LOG)
    try:
        assert _url(server, timeout=90).startswith("http://127.0.0.1:")
    finally:
        end_web_replay(server)


# The web viewer's HTTP port is 9090 only while that is free (a second `replay --web`, or a viewer
# left by something else, once made this test fail: ctrlbox.recording.reader.web_viewer_port).
def test_the_web_viewer_shows_the_recording_in_chromium(tmp_path):
    started, why = viewer_deps.chromium()
    if not started:
        pytest.skip(f"{why}: {viewer_deps.HINT}")
    pytest.importorskip("websockets", reason="the DevTools client needs websockets")
    from PIL import Image

    rrd = tmp_path / "run.rrd"
    p = ctrlbox("run", "-c", "energy", "--handover", "lqr", "--record", str(rrd))
    assert p.returncode == 0, p.stderr
    server = web_replay(rrd)
    browser = None
    try:
        url = _url(server)
        assert url.startswith("http://127.0.0.1:")  # served on loopback only
        browser = Chromium(tmp_path / "profile")
        browser.call("Page.navigate", url=url)
        deadline = time.monotonic() + 120  # the viewer's WebAssembly compiles in software
        image = browser.screenshot()
        while not shows_a_recording(image) and time.monotonic() < deadline:
            time.sleep(3)
            image = browser.screenshot()
        if image is not None:
            Image.fromarray(image.astype(np.uint8)).save(tmp_path / "viewer.png")  # to look at
        serving = server.poll() is None  # replay blocks while its viewer serves
    finally:
        if browser is not None:
            browser.close()
        err = end_web_replay(server)
    assert serving, f"replay returned while its web viewer was in use: {err}"
    assert shows_a_recording(image), "no coloured plots: an error page or a viewer still loading"
    assert server.returncode == 0, err  # Ctrl-C ends a web viewer normally
