"""The command line, run as a user runs it: in a subprocess."""

import json
import subprocess
import sys

import numpy as np
import pytest
from clitools import ctrlbox


def test_run_json_is_the_last_line_with_every_key():
    p = ctrlbox(
        "run",
        "--controller",
        "energy",
        "--handover",
        "lqr",
        "--task",
        "swingup",
        "--episodes",
        "2",
        "--seed",
        "1",
        "--json",
    )
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    for key in (
        "controller",
        "task",
        "target",
        "episodes",
        "returns",
        "return_mean",
        "return_std",
        "steps",
        "terminated",
        "switch_steps",
        "latency_us",
        "deadline_misses",
    ):
        assert key in summary
    assert summary["controller"] == "energy+lqr" and summary["episodes"] == 2
    assert len(summary["returns"]) == 2 and summary["return_mean"] > 5.0
    assert all(len(s) == 1 for s in summary["switch_steps"])
    assert set(summary["latency_us"]) >= {"p50", "p99", "max"}
    # The table went to stderr, so stdout is exactly the JSON line.
    assert len(p.stdout.strip().splitlines()) == 1
    assert "return (mean ± std)" in p.stderr


def test_run_prints_a_summary_table():
    p = ctrlbox("run", "-c", "pd", "--task", "stabilize", "--episodes", "2")
    assert p.returncode == 0, p.stderr
    assert "return (mean ± std)" in p.stdout and "latency p50 / p99 / max" in p.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["-c", "lqx"],
            "valid controllers: bc, dlstm, dt, energy, excite, invpend-lqr, lqr, mpc, pd, "
            "pendulum-energy",
        ),
        (["-c", "lqr", "--handover", "xyz"], "valid controllers"),
        (["-c", "lqr", "--target", "moon"], "valid targets: "),
        (["-c", "lqr", "--task", "balance"], "balance"),
        (["-c", "lqr", "-o", "Q=1,2"], "needs 4 values"),
        (["-c", "lqr", "-o", "speed=3"], "valid options: Q, R, discrete"),
        (["-c", "lqr", "-o", "oops"], "KEY=VALUE"),
        (["-c", "lqr", "--handover-angle", "30"], "needs --handover"),
        (["-c", "lqr", "--record", "run.txt"], ".rrd"),
        (["-c", "lqr", "--params", "qube"], "valid presets: paper, quanser"),
        (
            ["-c", "lqr", "--sensor-model", "--estimator", "magic"],
            "--estimator must be one of kalman, diff",
        ),
    ],
)
def test_bad_input_exits_2_with_a_clear_message(args, message):
    p = ctrlbox("run", *args, "--episodes", "1")
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert message in " ".join(p.stderr.split())


def test_eval_takes_the_simulated_targets_flags_as_run_does():
    # eval batches every episode; run with the same batch and the encoders' model is the same
    # simulation: equal returns, and the sensor model lowers them against the true state's.
    common = ("-c", "lqr", "--task", "stabilize", "--episodes", "3", "--json")
    runs = {
        name: ctrlbox(*args, *common)
        for name, args in {
            "eval": ("eval", "--sensor-model", "--sensor-noise", "0.5"),
            "run": ("run", "--batch-size", "3", "--sensor-model", "--sensor-noise", "0.5"),
            "true state": ("eval",),
        }.items()
    }
    ret = {}
    for name, p in runs.items():
        assert p.returncode == 0, (name, p.stderr)
        ret[name] = json.loads(p.stdout.strip().splitlines()[-1])["returns"]
    np.testing.assert_allclose(ret["eval"], ret["run"], rtol=1e-12)
    assert np.mean(ret["eval"]) < np.mean(ret["true state"])
    p = ctrlbox("eval", "-c", "lqr", "--task", "stabilize", "--port", "/dev/ttyACM0")
    assert p.returncode == 2
    assert "not an option of target 'sim'" in p.stderr and "ctrlbox eval --help'" in p.stderr


def test_controllers_lists_the_registry():
    p = ctrlbox("controllers")
    assert p.returncode == 0
    for name in ("pd", "lqr", "energy"):
        assert name in p.stdout
    assert "--handover" in p.stdout


def test_help_explains_each_command():
    p = ctrlbox("--help")
    assert p.returncode == 0
    for cmd in ("run", "controllers", "replay"):
        assert cmd in p.stdout
    p = ctrlbox("run", "--help")
    assert "--handover-angle" in p.stdout and "Example" in p.stdout


def test_the_core_does_not_import_torch_hw_learned_or_analysis():
    code = (
        "import sys; from ctrlbox.cli import app; from typer.testing import CliRunner;"
        "r = CliRunner().invoke(app, ['run', '-c', 'energy', '--handover', 'lqr',"
        " '--episodes', '1',"
        " '--sensor-model']);"
        "assert r.exit_code == 0, r.output;"
        # (python-control itself imports matplotlib, so that one is not ours to keep out.)
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'stable_baselines3')"
        " or m.startswith(('ctrlbox.hw', 'ctrlbox.learned', 'ctrlbox.analysis'))];"
        "assert not bad, bad"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr


def test_recorded_states_equal_the_trajectory_of_the_run(tmp_path):
    from ctrlbox import FurutaModel
    from ctrlbox.controllers import ControlContext
    from ctrlbox.loop import LoopConfig, run
    from ctrlbox.recording import STATE_NAMES, read_scalars, read_text_log
    from ctrlbox.registry import make_controller
    from ctrlbox.targets.sim import SimTarget
    from ctrlbox.tasks import get_task

    rrd = tmp_path / "swingup.rrd"
    args = ["run", "-c", "energy", "--handover", "lqr", "--episodes", "2", "--seed", "4"]
    p = ctrlbox(*args, "--record", str(rrd), "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    # The run is deterministic: the same run in-process gives the trajectory the CLI ran.
    model = FurutaModel()
    result = run(
        SimTarget(model, 0.004),
        make_controller("energy+lqr", ControlContext(model, 0.004)),
        get_task("swingup"),
        LoopConfig(episodes=2, seed=4),
    )
    assert summary["returns"] == [round(r, 6) for r in result.returns]
    states = np.concatenate([ep.states[:-1] for ep in result.episodes])
    for k, name in enumerate(STATE_NAMES):
        steps, values = read_scalars(rrd, f"/state/{name}")
        assert len(values) == len(states) == 3000
        np.testing.assert_array_equal(values, states[:, k])
    assert np.all(np.diff(steps) > 0)
    _, voltage = read_scalars(rrd, "/input/voltage")
    np.testing.assert_array_equal(voltage, np.concatenate([ep.applied for ep in result.episodes]))
    switches = read_text_log(rrd)
    offsets = (steps[0], steps[1500])  # global step of each episode's first row
    expected = [
        off + st for off, sw in zip(offsets, summary["switch_steps"], strict=True) for st in sw
    ]
    assert [step for step, _ in switches] == expected and len(expected) == 2
    assert all(text == "energy→lqr" for _, text in switches)


def test_a_stabilizer_on_the_swingup_task_warns_and_names_the_fixes():
    """LQR alone on the default task (swing-up) cannot swing up: one warning on stderr, so the
    --json line stays the only line of stdout."""
    p = ctrlbox("run", "-c", "lqr", "--duration", "0.2", "--json")
    assert p.returncode == 0, p.stderr
    warnings = [line for line in p.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, p.stderr
    assert "--task stabilize" in warnings[0] and "-c energy --handover lqr" in warnings[0]
    assert len(p.stdout.strip().splitlines()) == 1
    assert json.loads(p.stdout)["task"] == "swingup"
    # PD declares the same; the swing-up half of a handover pair counts, not its stabilizer.
    p = ctrlbox("run", "-c", "pd", "--handover", "lqr", "--duration", "0.2")
    assert p.returncode == 0, p.stderr
    assert "warning: pd only holds the pendulum near upright" in p.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["-c", "lqr", "--task", "stabilize"],
        ["-c", "energy", "--handover", "lqr"],
        ["-c", "lqr", "--takeover-after", "0.1", "--expert", "energy+lqr"],
    ],
)
def test_no_stabilizer_warning_where_the_start_fits(args):
    p = ctrlbox("run", *args, "--duration", "0.2")
    assert p.returncode == 0, p.stderr
    assert "warning:" not in p.stderr
