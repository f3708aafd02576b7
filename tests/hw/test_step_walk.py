"""The walk of one control step of ``ctrlbox run --controller dlstm --target hw``, file by file,
as docs/architecture.md ("One control step, file by file") draws it: traced with
``sys.setprofile`` over one step of the loop against the emulator. A change that sends the step
through another file of the project, or back into one it left, fails here and must redraw the
walk in the docs."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from hwtools import REALTIME

import ctrlbox

REPO = Path(ctrlbox.__file__).resolve().parent.parent


def _project_file(path: str) -> str | None:
    try:
        rel = Path(path).resolve().relative_to(REPO)
    except ValueError:
        return None
    text = str(rel)
    return None if "site-packages" in text or text.startswith(".") else text


def _walk(link: Path, streaming: bool) -> list[tuple[str, list[str]]]:
    """The project files entered during the third step of a run, in order, each with the
    functions entered there (a file named again was entered again)."""
    from ctrlbox import loop, registry
    from ctrlbox.controllers.base import ControlContext
    from ctrlbox.hw.target import HwTarget
    from ctrlbox.model import FurutaModel
    from ctrlbox.targets.base import TargetConfig
    from ctrlbox.tasks import get_task

    task = get_task("stabilize")
    model = FurutaModel()
    ctx = ControlContext(model=model, dt=task.dt, task=task.name)
    streaming = "true" if streaming else "false"
    controller = registry.make_controller("dlstm", ctx, streaming=streaming)
    options = {"port": str(link), "zero": "device", "tlog": "none"}
    target = HwTarget(model, task.dt, TargetConfig(options=options))
    events: list[tuple[str, str]] = []

    def profile(frame, event, arg):
        if event == "call" and (f := _project_file(frame.f_code.co_filename)) is not None:
            events.append((f, frame.f_code.co_name))

    read, reads = HwTarget.read, [0]

    def traced_read(self):  # tracing from the loop's third step on (the warm-up left out)
        reads[0] += 1
        if reads[0] == 3:
            sys.setprofile(profile)
        elif reads[0] == 4:
            sys.setprofile(None)
        return read(self)

    HwTarget.read = traced_read
    try:
        loop.run(target, controller, task, loop.LoopConfig(horizon=8))
    finally:
        sys.setprofile(None)
        HwTarget.read = read
        target.close()
    start = events.index(("hw/target.py", "read"))
    walk: list[tuple[str, list[str]]] = []
    for f, name in events[start:]:
        if walk and walk[-1][0] == f:
            if name not in walk[-1][1]:
                walk[-1][1].append(name)
        else:
            walk.append((f, [name]))
    return walk


def _collapsed(files: list[str]) -> list[str]:
    """``files`` with each repeat of the filter's (target, estimators) pair folded into one: a
    sample that queued behind the traced (slow) step is filtered as the step's own is."""
    out: list[str] = []
    for f in files:
        out.append(f)
        if out[-4:] == ["hw/target.py", "ctrlbox/estimators.py"] * 2:
            del out[-2:]
    return out


# What one step enters, in order: the estimate the last step's sample left (read), the policy
# (act), the command (write), the reward, then the device's next sample filtered (the next
# step's estimate) and the task's box on it. Only the model's files differ between the modes.
READ = ["hw/target.py"]
WRITE_TO_END = [
    "hw/target.py",  # write
    "ctrlbox/targets/safety.py",  # the soft arm limit and the voltage clamp
    "hw/target.py",
    "hw/link.py",  # the command on the wire
    "ctrlbox/tasks/furuta.py",  # the reward
    "hw/target.py",  # state: wait for the device's next sample
    "hw/link.py",
    "hw/target.py",
    "ctrlbox/estimators.py",  # the Kalman filter's update
    "hw/target.py",
    "ctrlbox/tasks/furuta.py",  # the box
]
ACT = {
    # one LSTM call on the new tokens, the action head (tokens.py)
    "streaming": ["learned/controller.py", "learned/models/dlstm.py", "learned/models/tokens.py"],
    # WindowPolicy.act and the token embedding (tokens.py) around the LSTM over the window
    "window": [
        "learned/controller.py",
        "learned/models/tokens.py",
        "learned/models/dlstm.py",
        "learned/models/tokens.py",
    ],
}


@REALTIME  # against the emulator at 250 Hz: a stalled machine can stop the run early
@pytest.mark.parametrize("mode", ["streaming", "window"])
@pytest.mark.emulator_args("--initial", "upright")
def test_one_control_step_enters_the_files_the_architecture_names(emulator, mode):
    walk = _walk(emulator.link_path, mode == "streaming")
    files = _collapsed([f for f, _ in walk if not f.startswith("tests/")])
    assert files == READ + ACT[mode] + WRITE_TO_END, walk
    # The task is asked twice, for two things, and for nothing else.
    furuta = [n for f, names in walk if f == "ctrlbox/tasks/furuta.py" for n in names]
    assert furuta == ["reward", "_cost", "out_of_bounds"], walk
    # Eight files besides ctrlbox/loop.py, which calls into them, in either mode.
    assert len(set(files)) == 8, sorted(set(files))
