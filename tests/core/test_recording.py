"""Rerun recordings: what is logged reads back exactly, at the right steps, and files are safe."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import ctrlbox
from ctrlbox import recording
from ctrlbox.recording import (
    STATE_NAMES,
    Recorder,
    check_recording,
    phase_rate_scale,
    read_scalars,
    read_text_log,
    replay,
    wrap_upright,
)
from ctrlbox.results import EpisodeResult, RunResult

DT = 1.0 / 250.0


def rollout(x0: list[float], T: int, seed: int, switch_at: list[int]) -> EpisodeResult:
    """A real trajectory of the CasADi plant under a varying voltage, with handover modes."""
    model = ctrlbox.FurutaModel()
    rng = np.random.default_rng(seed)
    u = 4.0 * np.sin(np.arange(T) * 0.05) + rng.normal(0.0, 0.5, T)
    xs = [np.asarray(x0, dtype=float)]
    for k in range(T):
        xs.append(model.step(xs[-1], u[k], DT))
    states = np.array(xs)
    modes = np.zeros(T, dtype=int)
    switches = []
    for n, s in enumerate(switch_at):
        modes[s:] = (n + 1) % 2
        names = ("energy", "lqr") if n % 2 == 0 else ("lqr", "energy")
        switches.append((s, *names))
    return EpisodeResult(
        states=states,
        estimates=states[:-1] + rng.normal(0.0, 1e-3, (T, 4)),
        actions=u,
        applied=np.clip(u, -5.0, 5.0),
        rewards=rng.uniform(0.0, DT, T),
        modes=modes,
        mode_names=("energy", "lqr"),
        switches=switches,
        latency_us=rng.uniform(5.0, 50.0, T),
        dt=DT,
    )


@pytest.fixture(scope="module")
def episodes() -> list[EpisodeResult]:
    return [
        rollout([0.1, 0.3, -0.5, 2.0], 300, seed=1, switch_at=[120]),
        rollout([-0.2, 2.9, 1.0, -3.0], 200, seed=2, switch_at=[40, 150]),
    ]


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory, episodes: list[EpisodeResult]):
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    run = RunResult("energy", "swingup", "sim", episodes, seed=3)
    with Recorder(path) as rec:
        rec.log_run(run)
    return path


def offsets(episodes: list[EpisodeResult]) -> list[int]:
    return [0, *np.cumsum([e.steps for e in episodes])[:-1].tolist()]


def expected_steps(episodes: list[EpisodeResult]) -> np.ndarray:
    return np.concatenate(
        [o + np.arange(e.steps) for o, e in zip(offsets(episodes), episodes, strict=True)]
    )


def test_states_and_estimates_read_back_exactly(rrd, episodes):
    steps = expected_steps(episodes)
    for k, name in enumerate(STATE_NAMES):
        got_steps, got = read_scalars(rrd, f"/state/{name}")
        np.testing.assert_array_equal(got_steps, steps)
        # Scalars are float64: the logged values come back bit for bit.
        np.testing.assert_array_equal(got, np.concatenate([e.states[:-1, k] for e in episodes]))
        _, est = read_scalars(rrd, f"/estimate/{name}")
        np.testing.assert_array_equal(est, np.concatenate([e.estimates[:, k] for e in episodes]))


@pytest.mark.parametrize(
    ("entity", "field"),
    [
        ("/input/command", "actions"),
        ("/input/voltage", "applied"),
        ("/reward", "rewards"),
        ("/handover/mode", "modes"),
        ("/timing/latency_us", "latency_us"),
    ],
)
def test_series_read_back_exactly(rrd, episodes, entity, field):
    got_steps, got = read_scalars(rrd, entity)
    np.testing.assert_array_equal(got_steps, expected_steps(episodes))
    want = np.concatenate([getattr(e, field) for e in episodes]).astype(float)
    np.testing.assert_array_equal(got, want)


def test_time_and_episode_timelines(rrd, episodes):
    chunks = recording.read_chunks(rrd, content="/state/alpha", components="Scalars:scalars")
    batches = [c.to_record_batch() for c in chunks]
    step = np.concatenate([b.column("step").to_numpy() for b in batches])
    nanos = np.concatenate([b.column("time").cast("int64").to_numpy() for b in batches])
    episode = np.concatenate([b.column("episode").to_numpy() for b in batches])
    order = np.argsort(step)
    # Exact nanoseconds: 3 steps at 4 ms are 12_000_000 ns, not 11_999_999.
    want_ns = np.concatenate([np.round(np.arange(e.steps) * DT * 1e9) for e in episodes])
    np.testing.assert_array_equal(nanos[order], want_ns.astype(np.int64))
    want_ep = np.concatenate([np.full(e.steps, i) for i, e in enumerate(episodes)])
    np.testing.assert_array_equal(episode[order], want_ep)


def test_handover_switches_at_their_global_steps(rrd, episodes):
    want = [
        (o + s, f"{a}→{b}")
        for o, e in zip(offsets(episodes), episodes, strict=True)
        for s, a, b in e.switches
    ]
    assert read_text_log(rrd, "/handover/switch") == want
    assert want == [(120, "energy→lqr"), (340, "energy→lqr"), (450, "lqr→energy")]


def test_phase_points_and_trace(rrd, episodes):
    w0 = phase_rate_scale(ctrlbox.FurutaParams())
    steps, rows = recording.read_component(rrd, "/phase/alpha", "Points2D:positions")
    np.testing.assert_array_equal(steps, expected_steps(episodes))
    points = np.array([r[0] for r in rows.to_pylist()])
    x = np.concatenate([e.states[:-1] for e in episodes])
    want = np.column_stack([wrap_upright(x[:, 1]), x[:, 3] / w0]).astype(np.float32)
    np.testing.assert_array_equal(points.astype(np.float32), want)

    trace_steps, strips = recording.read_component(rrd, "/phase/alpha/trace", "LineStrips2D:strips")
    np.testing.assert_array_equal(trace_steps, offsets(episodes))
    starts = np.cumsum([0, *[e.steps for e in episodes]])
    for k, strip_list in enumerate(strips.to_pylist()):
        mine = want[starts[k] : starts[k + 1]]
        traced = np.concatenate([np.array(s, dtype=np.float32) for s in strip_list])
        wraps = np.count_nonzero(np.abs(np.diff(mine[:, 0])) > np.pi)
        # The strips are the episode's points in order, cut only where α wraps (a cut can drop a
        # lone point), and no strip jumps across the ±π seam.
        assert len(mine) - wraps <= len(traced) <= len(mine)
        assert all(np.abs(np.diff(np.array(s)[:, 0])).max() < np.pi for s in strip_list)
        rows = {tuple(p) for p in mine}
        assert all(tuple(p) in rows for p in traced)


def test_rig_transforms_follow_the_angles(rrd, episodes):
    x = np.concatenate([e.states[:-1] for e in episodes])
    _, arm = recording.read_component(rrd, "/rig/arm", "Transform3D:quaternion")
    q = np.array([r[0] for r in arm.to_pylist()])  # xyzw
    np.testing.assert_allclose(q[:, :2], 0.0)
    np.testing.assert_allclose(2 * np.arctan2(q[:, 2], q[:, 3]), x[:, 0], atol=1e-6)

    _, pend = recording.read_component(rrd, "/rig/arm/pendulum", "Transform3D:quaternion")
    q = np.array([r[0] for r in pend.to_pylist()])
    # Rotation about +x (the arm) by alpha: (0, 0, -1), hanging, goes to (0, sin α, -cos α).
    angle = 2 * np.arctan2(q[:, 0], q[:, 3])
    np.testing.assert_allclose(np.sin(angle), np.sin(x[:, 1]), atol=1e-6)
    np.testing.assert_allclose(np.cos(angle), np.cos(x[:, 1]), atol=1e-6)
    _, tr = recording.read_component(rrd, "/rig/arm/pendulum", "Transform3D:translation")
    lr = ctrlbox.FurutaParams().Lr
    np.testing.assert_allclose(np.array([r[0] for r in tr.to_pylist()]), [[lr, 0, 0]] * len(x))


def test_summary_and_blueprint_are_in_the_file(rrd, episodes):
    from rerun.chunk import RrdReader

    chunks = recording.read_chunks(rrd, content="/summary", components="TextDocument:text")
    assert len(chunks) == 1 and chunks[0].is_static
    text = chunks[0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert "| controller | energy |" in text
    assert "| steps | [300, 200] |" in text
    assert RrdReader(rrd).blueprints(), "the layout must ship with the recording"
    check_recording(rrd)


def test_file_is_written_atomically(tmp_path, episodes):
    final = tmp_path / "sub" / "run.rrd"
    rec = Recorder(final)
    rec.log_episode(0, episodes[0], 0)
    rec._rec.flush()
    # Until close() nothing appears under the final name; the data goes to a hidden .part file.
    assert not final.exists()
    (part,) = final.parent.glob(".run.*.rrd.part")
    assert part.stat().st_size > 0
    rec.close()
    assert final.exists() and not part.exists()
    rec.close()  # idempotent
    umask = os.umask(0)
    os.umask(umask)
    assert final.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    np.testing.assert_array_equal(
        read_scalars(final, "/state/theta")[1], episodes[0].states[:-1, 0]
    )


def test_unclosed_recorder_leaves_no_final_file(tmp_path, episodes):
    final = tmp_path / "run.rrd"
    rec = Recorder(final)
    rec.log_episode(0, episodes[0], 0)
    del rec  # dropped without close(), as when the run dies
    assert not final.exists()
    assert list(tmp_path.glob(".run.*.rrd.part"))


def test_corrupt_files_are_refused(tmp_path, rrd):
    data = rrd.read_bytes()
    random = tmp_path / "random.rrd"
    random.write_bytes(np.random.default_rng(0).bytes(5000))
    truncated = tmp_path / "truncated.rrd"
    truncated.write_bytes(data[: len(data) // 2])
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    for bad in (random, truncated, empty):
        with pytest.raises(ValueError, match="not a readable Rerun recording"):
            check_recording(bad)
        with pytest.raises(ValueError, match="not a readable Rerun recording"):
            replay(bad)
        with pytest.raises(ValueError, match="not a readable Rerun recording"):
            read_scalars(bad, "/state/theta")
    with pytest.raises(ValueError, match="no recording at"):
        replay(tmp_path / "missing.rrd")
    other = tmp_path / "other_version.rrd"
    other.write_bytes(data[:5] + bytes([data[5] - 1]) + data[6:])
    with pytest.raises(ValueError, match=r"written by Rerun 0\.40"):
        replay(other)


def test_read_scalars_names_a_missing_entity(rrd):
    with pytest.raises(ValueError, match="no Scalars:scalars at /state/nope"):
        read_scalars(rrd, "/state/nope")


def test_replay_runs_the_bundled_viewer_on_loopback(monkeypatch, rrd):
    import ctrlbox.recording.reader as reader

    calls, started = [], []
    real_popen = subprocess.Popen

    class FakeViewer:
        """A viewer that exits 0 at once and leaves a process of its group behind (a real one)."""

        def __init__(self, command, **options):
            # the viewer dies with the command: an exec wrapper asks for the parent-death signal
            # (no preexec_fn, which can deadlock a child of a threaded process), and it runs in a
            # group of its own that replay stops when the viewer is done
            start = command.index(recording.viewer_executable())
            assert command[:3] == [sys.executable, "-I", "-S"] and "PDEATHSIG" in command[4]
            calls.append(command[start:])
            assert "preexec_fn" not in options and options.get("process_group") == 0, options
            self.left = real_popen(["sleep", "60"], process_group=0)
            started.append(self.left)
            self.pid = self.left.pid

        def wait(self, timeout=None):
            return 0

        def poll(self):
            self.left.poll()  # reaps what replay's SIGTERM ended
            return 0

    monkeypatch.setattr(subprocess, "Popen", FakeViewer)
    monkeypatch.setattr(reader, "has_display", lambda: True)
    replay(rrd)
    replay(rrd, web=True)
    # nothing of a viewer's group outlives replay
    assert [p.poll() for p in started] == [-signal.SIGTERM] * 2
    native, web = calls
    assert native[:2] == [recording.viewer_executable(), str(rrd)]
    assert os.access(native[0], os.X_OK)
    # Both serve gRPC; both on loopback only (the native viewer's default is 0.0.0.0:9876).
    assert native[native.index("--bind") + 1] == "127.0.0.1" and "--web-viewer" not in native
    assert "--web-viewer" in web and web[web.index("--bind") + 1] == "127.0.0.1"
    assert 0 < int(web[web.index("--web-viewer-port") + 1]) < 65536


def test_the_web_viewer_takes_a_free_port_when_9090_is_held():
    import socket

    from ctrlbox.recording.reader import web_viewer_port
    from ctrlbox.recording.writer import WEB_VIEWER_PORT

    with socket.socket() as held:
        try:
            held.bind(("127.0.0.1", WEB_VIEWER_PORT))
        except OSError:
            pytest.skip(f"port {WEB_VIEWER_PORT} is held here already")
        held.listen()
        port = web_viewer_port()
        assert port != WEB_VIEWER_PORT
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", port))  # free indeed
    assert web_viewer_port() == WEB_VIEWER_PORT  # released: the default again


def test_recorder_arguments_are_checked(tmp_path, episodes):
    with pytest.raises(ValueError, match="path to save to"):
        Recorder()
    with pytest.raises(ValueError, match=r"must end in \.rrd"):
        Recorder(tmp_path / "run.txt")
    e = episodes[0]
    bad = EpisodeResult(
        e.states[:-2], e.estimates, e.actions, e.applied, e.rewards, e.modes, e.mode_names
    )
    with Recorder(tmp_path / "bad.rrd") as rec, pytest.raises(ValueError, match="states"):
        rec.log_episode(0, bad, 0)


@given(st.floats(-50.0, 50.0) | st.sampled_from([np.pi, -np.pi, 0.0, 2 * np.pi, 3 * np.pi]))
def test_wrap_upright(alpha):
    w = wrap_upright(np.array([alpha]))[0]
    assert -np.pi < w <= np.pi
    assert np.isclose(np.cos(w), -np.cos(alpha), atol=1e-9)
    assert np.isclose(np.sin(w), -np.sin(alpha), atol=1e-9)


def test_import_does_not_load_rerun():
    code = "import ctrlbox, ctrlbox.recording, sys; print('rerun' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_viewer_group_left_with_only_a_zombie_counts_as_ended():
    """replay stops its viewer's process group and waits until nothing in it runs. A child the
    viewer left (its browser launcher) stays a zombie where nothing reaps orphans (a container's
    PID 1): it must not count, or every Ctrl-C of ``replay --web`` waited out SIGTERM's grace
    and SIGKILL's (15 s; over the web viewer test's 20 s on a loaded machine)."""
    import subprocess
    import sys
    import time

    from ctrlbox.recording.reader import _group_alive

    child = subprocess.Popen([sys.executable, "-c", "pass"], process_group=0)
    try:
        deadline = time.monotonic() + 30
        state = b""
        while time.monotonic() < deadline and state != b"Z":  # not reaped: a zombie
            with open(f"/proc/{child.pid}/stat", "rb") as f:
                state = f.read().rsplit(b")", 1)[1].split()[0]
            time.sleep(0.05)
        assert state == b"Z"
        assert not _group_alive(child.pid)
    finally:
        child.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], process_group=0)
    try:
        assert _group_alive(live.pid)
    finally:
        live.kill()
        live.wait()
