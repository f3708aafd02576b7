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

    # Traced from the controller's third call (the warm-up left out) to its fourth: the step.
    policy = type(controller)
    act, calls = policy.__call__, [0]

    def traced_act(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 3:
            sys.setprofile(profile)
        elif calls[0] == 4:
            sys.setprofile(None)
        return act(self, *args, **kwargs)

    policy.__call__ = traced_act
    try:
        loop.run(target, controller, task, loop.LoopConfig(horizon=8))
    finally:
        sys.setprofile(None)
        policy.__call__ = act
        target.close()
    start = next(i for i, (f, _) in enumerate(events) if f == "learned/controller.py")
    walk: list[tuple[str, list[str]]] = []
    for f, name in events[start:]:
        if walk and walk[-1][0] == f:
            if name not in walk[-1][1]:
                walk[-1][1].append(name)
        else:
            walk.append((f, [name]))
    return walk


# What one step enters, in order: the policy (act), then the rig's step (the command through the
# safety law, on the wire, the device's next sample in, filtered: the next step's estimate), then
# the task (the reward, the box). Only the model's files differ between the modes, and not in
# which.
ACT = {
    # one LSTM call on the new tokens, then the action head (tokens.py)
    "streaming": ["learned/controller.py", "learned/models/dlstm.py", "learned/models/tokens.py"],
    # the LSTM over the window, the token embedding and the action head (tokens.py) inside it
    "window": ["learned/controller.py", "learned/models/dlstm.py", "learned/models/tokens.py"],
}
STEP_AND_TASK = [
    "hw/target.py",  # step
    "ctrlbox/targets/safety.py",  # the soft arm limit and the voltage clamp
    "hw/link.py",  # the command out, the device's next sample in
    "ctrlbox/estimators.py",  # the Kalman filter's update
    "ctrlbox/tasks/furuta.py",  # the reward, then the box
]


@REALTIME  # against the emulator at 250 Hz: a stalled machine can stop the run early
@pytest.mark.parametrize("mode", ["streaming", "window"])
@pytest.mark.emulator_args("--initial", "upright")
def test_one_control_step_enters_the_files_the_architecture_names(emulator, mode):
    walk = _walk(emulator.link_path, mode == "streaming")
    files = [f for f, _ in walk if not f.startswith("tests/")]
    assert files == ACT[mode] + STEP_AND_TASK, walk
    # Each file entered once; the task asked for two things, and for nothing else.
    assert len(set(files)) == len(files) == 8, files
    furuta = [n for f, names in walk if f == "ctrlbox/tasks/furuta.py" for n in names]
    assert furuta == ["reward", "_cost", "out_of_bounds"], walk
