"""The experiment grid: experiment files refused with their line, cells that resume, engines that
agree. Tiny models on a tiny dataset, through the command line as a user runs it."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest
from clitools import ctrlbox, ctrlbox_command, env_wide

from ctrlbox.analysis.experiment import ExperimentError, load_experiment
from ctrlbox.learned.train import DEFAULT_PRECISION, resolve_precision

# The grid's folder for the quick budget at the default precision, as this CPU resolves it
# (bf16 where it has AVX-512 bf16 or AMX, else fp32: results under quick/).
_USED = resolve_precision(DEFAULT_PRECISION, "cpu")[0]
QUICK = "quick" if _USED == "fp32" else f"quick-{_USED}"

TINY = "model_options = { hidden = 16, n_layer = 1, K = 4 }"


def experiment_file(tmp_path: Path, body: str = "", steps: int = 20, epochs: int = 1) -> Path:
    text = textwrap.dedent(
        f"""\
        [budgets.quick]
        epochs = {epochs}
        steps_per_epoch = {steps}
        warmup_steps = 5
        eval_episodes = 2

        [datasets.tiny]
        id = "ctrlbox/stabilize/tiny-v0"
        task = "stabilize"
        behavior = "lqr"
        episodes = 6
        """
    )
    path = tmp_path / "exp.toml"
    path.write_text(text + textwrap.dedent(body))
    return path


GRID_2 = f"""
[[grid]]
table = "t"
dataset = "tiny"
models = ["dlstm", "bc"]
{TINY}
"""


@pytest.fixture
def minari(dataset, monkeypatch):
    """The session's tiny dataset root, for the subprocesses too."""
    return os.environ["MINARI_DATASETS_PATH"]


def run_grid(exp: Path, tmp_path: Path, *extra: str, name: str = "results"):
    return ctrlbox(
        "grid",
        "run",
        str(exp),
        "--budget",
        "quick",
        "--results",
        str(tmp_path / name),
        "--runs",
        str(tmp_path / f"runs-{name}"),
        "--allow-dirty",  # the tests run on a checkout with uncommitted changes too
        *extra,
        timeout=600,
    )


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"  # a zombie has ended


def results_of(folder: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob(f"{QUICK}/*.json"))}


# ---------------------------------------------------------------------- the experiment file


@pytest.mark.parametrize(
    ("body", "line", "reason"),
    [
        ('[[grid]]\ndataset = "tiny"\nmodels = ["dt", "gpt"]\n', 14, "unknown model 'gpt'"),
        ('[[grid]]\ndataset = "nope"\n', 13, "unknown dataset 'nope'"),
        ('[[grid]]\ndataset = "tiny"\nlearning_rate = 3\n', 14, "unknown grid key"),
        (
            '[[grid]]\ndataset = "tiny"\nmodels = ["bc"]\n\n[[grid]]\ndataset = "tiny"\n',
            16,
            "tiny.bc.paper.s0 is made twice (also by the grid at line 12)",
        ),
        (
            '[[grid]]\ndataset = "tiny"\nbatch_size = 0\n',
            14,
            "batch_size must be an integer in [1, 1e+06]",
        ),
        (
            '[[grid]]\ndataset = "tiny"\nmodels = ["bc"]\n\n[[rig]]\nrow = "r"\n'
            'cell = "tiny.bc.paper.s0"\nseeds = [0, 1]\n',
            16,
            "seeds [0, 1] name cells the grid does not make: tiny.bc.paper.s1",
        ),
        (
            '[[grid]]\ndataset = "tiny"\nmodels = ["bc"]\n\n[[rig]]\nrow = "r"\n'
            'cell = "tiny.bc.paper.s0"\nseeds = [-1]\n',
            16,
            "seeds must be a list of seeds (integers >= 0), got [-1]",
        ),
        (
            '[datasets.x]\nid = "ctrlbox/cartpole/a-v0"\ntask = "cartpole"\nbehavior = "lqr"\n',
            14,
            "unknown task 'cartpole'; valid tasks: ",
        ),
    ],
)
def test_a_malformed_experiment_file_is_refused_with_its_line(tmp_path, body, line, reason):
    path = experiment_file(tmp_path, body)
    with pytest.raises(ExperimentError) as info:
        load_experiment(path)
    assert f"exp.toml:{line}: " in str(info.value)
    assert reason in str(info.value)


def test_an_unreadable_experiment_file_is_one_error_naming_it(tmp_path):
    binary = tmp_path / "exp.toml"
    binary.write_bytes(b"\xff\xfe[grid]\x00")
    with pytest.raises(ExperimentError, match=r"is not a text \(TOML\) experiment file"):
        load_experiment(binary)
    with pytest.raises(ExperimentError, match=r"cannot read experiment file .*none\.toml"):
        load_experiment(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid\n")
    with pytest.raises(ExperimentError, match=r"bad\.toml: not valid TOML"):
        load_experiment(bad)


def test_an_unknown_budget_key_is_refused_and_nothing_runs(tmp_path):
    path = experiment_file(tmp_path, GRID_2)
    path.write_text(path.read_text().replace("warmup_steps = 5", "warmup = 5"))
    out = ctrlbox("grid", "run", str(path), "--budget", "quick", "--results", str(tmp_path / "r"))
    assert out.returncode == 2
    assert "exp.toml:4: unknown budget key 'warmup'" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "r").exists()


def test_an_unknown_budget_name_lists_the_budgets(tmp_path):
    out = ctrlbox("grid", "status", str(experiment_file(tmp_path, GRID_2)), "--budget", "gpu")
    assert out.returncode == 2
    assert "no budget 'gpu'; budgets: quick" in out.stderr


def test_cells_expand_as_the_product_of_the_lists(tmp_path):
    body = '[[grid]]\ndataset = "tiny"\ncompat = ["paper", "release"]\nseeds = [0, 1]\n'
    exp = load_experiment(experiment_file(tmp_path, body))
    assert len(exp.cells) == 3 * 2 * 2
    assert {c.id for c in exp.select("dt")} >= {"tiny.dt.release.s1", "tiny.dt.paper.s0"}
    assert len(exp.select("*.release.s1")) == 3


# ---------------------------------------------------------------------- running


def test_a_cells_batch_size_is_in_its_id_and_reaches_the_training(minari, tmp_path):
    body = '[[grid]]\ndataset = "tiny"\nmodels = ["bc"]\nbatch_size = 3\n' + TINY + "\n"
    exp = experiment_file(tmp_path, body)
    (cell,) = load_experiment(exp).cells
    assert cell.id == "tiny.bc-K=4-hidden=16-n_layer=1-batch_size=3.paper.s0"
    assert run_grid(exp, tmp_path).returncode == 0
    config = json.loads((tmp_path / "runs-results" / QUICK / cell.id / "config.json").read_text())
    assert config["meta"]["train_config"]["batch_size"] == 3
    assert results_of(tmp_path / "results")[cell.id]["cell"]["batch_size"] == 3


def test_a_grid_runs_writes_results_and_skips_them_next_time(minari, tmp_path):
    exp = experiment_file(tmp_path, GRID_2)
    out = run_grid(exp, tmp_path, "--workers", "2")
    assert out.returncode == 0, out.stderr
    # the summary's return column counts the budget's episodes (2), not the paper's 30
    assert "return (2 ep.)" in out.stderr and "30 ep." not in out.stderr
    # each cell's progress lines give its pace and the time its training has left
    paced = re.findall(r"step (\d+)/(\d+), loss [\d.]+, ([\d.]+) steps/s, ~(.+) left", out.stderr)
    assert paced and all(float(rate) > 0 for _, _, rate, _ in paced), out.stderr
    results = results_of(tmp_path / "results")
    assert set(results) == {
        "tiny.dlstm-K=4-hidden=16-n_layer=1.paper.s0",
        "tiny.bc-K=4-hidden=16-n_layer=1.paper.s0",
    }
    for res in results.values():
        assert len(res["returns"]) == 2
        assert res["mean"] == pytest.approx(sum(res["returns"]) / 2)
        assert res["dataset"]["id"] == "ctrlbox/stabilize/tiny-v0"
        assert len(res["dataset"]["sha256"]) == 64
        assert res["budget"]["steps_per_epoch"] == 20
        assert res["learning_curve"][0]["step"] == 20
        assert res["code"]["torch"].startswith("2.")
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "results").rglob("*.json")}
    again = run_grid(exp, tmp_path)
    assert again.returncode == 0
    assert "2 done already, 0 to run" in again.stderr
    # a cell done in one precision is done in the other too, unless forced
    other = "fp32" if _USED == "bf16" else "bf16"
    cross = run_grid(exp, tmp_path, "--precision", other, "--only", "*bc*")
    assert cross.returncode == 0 and "1 done already, 0 to run" in cross.stderr
    assert mtimes == {p: p.stat().st_mtime_ns for p in (tmp_path / "results").rglob("*.json")}
    status = ctrlbox(
        "grid",
        "status",
        str(exp),
        "--budget",
        "quick",
        "--results",
        str(tmp_path / "results"),
        "--json",
    )
    rows = json.loads(status.stdout.splitlines()[-1])
    assert [r["state"] for r in rows] == ["done", "done"]
    # as a table: each cell's id whole, its return and its training CPU time
    shown = ctrlbox(
        "grid", "status", str(exp), "--budget", "quick", "--results", str(tmp_path / "results")
    )
    assert shown.returncode == 0, shown.stderr
    for r in rows:
        (line,) = [x for x in shown.stdout.splitlines() if r["id"] in x]
        assert f"{r['mean']:.3f}±{r['std']:.3f}" in line
        assert f"{r['cpu_s'] / 60:.0f} min" in line
    assert "2 done, 0 running, 0 partial, 0 missing of 2 cells" in shown.stdout


def test_local_and_ray_engines_write_the_same_results(minari, tmp_path):
    pytest.importorskip("ray")
    exp = experiment_file(tmp_path, GRID_2)
    local = run_grid(exp, tmp_path, "--workers", "2", name="local")
    assert local.returncode == 0, local.stderr
    ray = run_grid(exp, tmp_path, "--engine", "ray", "--workers", "2", name="ray")
    assert ray.returncode == 0, ray.stderr
    a, b = results_of(tmp_path / "local"), results_of(tmp_path / "ray")
    assert set(a) == set(b) and len(a) == 2
    for key in a:
        assert a[key]["returns"] == b[key]["returns"]
        assert [r["loss"] for r in a[key]["learning_curve"]] == [
            r["loss"] for r in b[key]["learning_curve"]
        ]


def test_a_grid_killed_mid_cell_leaves_no_result_and_resumes_where_it_stopped(minari, tmp_path):
    body = f'[[grid]]\ndataset = "tiny"\nmodels = ["dlstm"]\n{TINY}\n'
    exp = experiment_file(tmp_path, body, steps=150, epochs=3)
    cell = "tiny.dlstm-K=4-hidden=16-n_layer=1.paper.s0"
    curve = tmp_path / "runs-results" / QUICK / cell / "learning_curve.json"
    cmd = ctrlbox_command(
        "grid",
        "run",
        str(exp),
        "--budget",
        "quick",
        "--results",
        str(tmp_path / "results"),
        "--runs",
        str(tmp_path / "runs-results"),
        "--allow-dirty",
    )
    proc = subprocess.Popen(
        cmd,
        env=env_wide(),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while not curve.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert workers  # the pool's worker trains the cell
    os.kill(proc.pid, signal.SIGKILL)  # the grid process alone, mid-cell
    proc.wait()
    deadline = time.monotonic() + 20  # the kernel ends its workers with it (no orphan trains on)
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in workers)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    epochs_before = json.loads(curve.read_text())
    assert 1 <= len(epochs_before) < 3
    assert not list((tmp_path / "results").rglob("*.json"))  # no half result

    resumed = run_grid(exp, tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    result = results_of(tmp_path / "results")[cell]
    assert len(result["learning_curve"]) == 3
    # the epochs trained before the kill are kept, not trained again
    assert result["learning_curve"][0]["loss"] == epochs_before[0]["loss"]
    assert result["learning_curve"][0]["train_seconds"] == epochs_before[0]["train_seconds"]
    # and on the CPU the resumed cell ends where an uninterrupted one does
    fresh = run_grid(exp, tmp_path, name="fresh")
    assert fresh.returncode == 0, fresh.stderr
    assert results_of(tmp_path / "fresh")[cell]["returns"] == result["returns"]


def test_cells_whose_dataset_is_missing_wait_and_are_named(minari, tmp_path):
    body = GRID_2 + (
        '\n[datasets.later]\nid = "ctrlbox/stabilize/not-yet-v0"\ntask = "stabilize"\n'
        'behavior = "pd"\n\n[[grid]]\ndataset = "later"\nmodels = ["bc"]\n'
        f"{TINY}\n"
    )
    exp = experiment_file(tmp_path, body)
    out = run_grid(exp, tmp_path, "--only", "later")
    assert out.returncode == 2
    (error,) = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    # the hint names the dataset, and the datasets line that collects it alone
    assert "ctrlbox/stabilize/not-yet-v0" in error
    assert f"ctrlbox grid datasets {exp} --only later," in error
    assert "Traceback" not in out.stderr
    dry = ctrlbox("grid", "datasets", str(exp), "--only", "later", "--dry-run")
    assert dry.returncode == 0
    assert "collect --task stabilize --behavior pd --name not-yet" in " ".join(dry.stderr.split())
    assert "tiny" not in dry.stderr  # the dataset that exists is not among them


def test_a_rig_row_runs_a_cell_checkpoint_through_the_emulator(minari, tmp_path):
    body = (
        f'[[grid]]\ndataset = "tiny"\nmodels = ["bc"]\n{TINY}\n\n'
        '[[rig]]\nrow = "BC stabilization after 2 s"\n'
        'cell = "tiny.bc-K=4-hidden=16-n_layer=1.paper.s0"\n'
        'args = ["--takeover-after", "2", "--expert", "energy+lqr", "--duration", "3"]\n'
    )
    exp = experiment_file(tmp_path, body)
    assert run_grid(exp, tmp_path).returncode == 0

    def rig(episodes: int):
        return ctrlbox(
            "grid", "rig", str(exp), "--budget", "quick", "--episodes", str(episodes),
            "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs-results"),
            timeout=300,
        )  # fmt: skip

    out = rig(2)
    assert out.returncode == 0, out.stderr
    # each episode's line says where the row is and, before its last episode, the time left
    assert re.search(r"episode 1/2: [\d.-]+, ~.+ left of this row", out.stderr), out.stderr
    assert re.search(r"episode 2/2: [\d.-]+\n", out.stderr), out.stderr
    (row,) = (tmp_path / "results" / "rig").glob("*.json")
    result = json.loads(row.read_text())
    assert result["episodes"] == 2 and len(result["returns"]) == 2
    # what the row rests on: the commit and CPU, and the hash of the weights it ran
    weights = next((tmp_path / "runs-results").rglob("model.safetensors")).read_bytes()
    assert result["checkpoint_sha256"] == hashlib.sha256(weights).hexdigest()
    assert result["code"]["git_commit"] and result["code"]["cpu"]
    # the expert's 2 s always run (500 steps at 250 Hz, through the serial link); the tiny BC
    # that takes over may let the pendulum fall before the 3 s are up
    assert all(500 < n <= 750 for n in result["steps"]), result["steps"]
    assert result["mean"] == pytest.approx(sum(result["returns"]) / 2)
    # energy+lqr swings up in about 1 s and holds it upright for the next: reward near 0.004 a
    # step (the most there is) for most of its second second
    assert min(result["returns"]) > 0.5, result["returns"]
    assert "--takeover-after 2" in result["command"] and "/tmp" not in result["command"]
    assert result["seed"] == 0 and row.name == "bc-stabilization-after-2-s.s0.json"
    # the host's load at each episode's start: > 0 while this test's own emulator starts
    assert len(result["load_average"]) == 2 and all(x > 0 for x in result["load_average"])
    # a row and seed with as many episodes is not run again (and its file is left as it was)
    again = rig(2)
    assert again.returncode == 0, again.stderr
    assert "done already: BC stabilization after 2 s, seed 0 (2 ep.)" in again.stderr
    # and it says in one line that everything selected is done
    assert again.stderr.strip().splitlines()[-1] == (
        "done already: all 1 selected rows and seeds have results of at least 2 episodes "
        "(--force runs them again)"
    )
    assert json.loads(row.read_text()) == result
