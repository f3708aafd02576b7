"""Datasets: Minari round trip, atomic writes, listing and TQ, classical and PPO collection."""

import json

import minari
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from ctrlbox.controllers.base import ControlContext
from ctrlbox.learned import collect as col
from ctrlbox.learned import datasets as ds
from ctrlbox.learned import ppo
from ctrlbox.learned.commands import collect, datasets
from ctrlbox.model import FurutaModel
from ctrlbox.registry import make_controller
from ctrlbox.tasks import observation, reward
from ctrlbox.tasks.envs import FurutaEnv

KEYS = ("observations", "actions", "rewards", "terminations", "truncations", "states")


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _collected(res) -> dict:
    """The JSON summary on the last line of a ``collect --json`` that succeeded."""
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout.strip().splitlines()[-1])


def _cli() -> typer.Typer:
    """The two dataset commands as the ctrlbox CLI registers them."""
    app = typer.Typer()
    app.command(name="collect")(collect)
    app.command(name="datasets")(datasets)
    return app


def fake_episode(rng, T, terminated=False, reward_value=None):
    states = rng.normal(size=(T + 1, 4))
    term = np.zeros(T, dtype=bool)
    trunc = np.zeros(T, dtype=bool)
    term[-1] = terminated
    trunc[-1] = not terminated
    rewards = rng.uniform(0, 0.004, T) if reward_value is None else np.full(T, reward_value)
    return {
        "observations": observation(states),
        "actions": rng.normal(0, 3, size=(T, 1)).astype(np.float32),
        "rewards": rewards,
        "terminations": term,
        "truncations": trunc,
        "states": states,
        "infos": {"voltage": rng.normal(size=(T + 1, 1))},
    }


def test_round_trip_through_minari_keeps_every_array(minari_root):
    rng = np.random.default_rng(0)
    episodes = [fake_episode(rng, 40), fake_episode(rng, 7, terminated=True), fake_episode(rng, 1)]
    path = ds.write_dataset("ctrlbox/swingup/rt-v0", episodes, "swingup", "energy+lqr", "expert")
    assert path == minari_root / "ctrlbox" / "swingup" / "rt-v0"
    back = ds.load_episodes("ctrlbox/swingup/rt-v0")
    assert len(back) == len(episodes)
    for mine, theirs in zip(episodes, back, strict=True):
        for key in KEYS:
            assert theirs[key].dtype == np.asarray(mine[key]).dtype, key
            np.testing.assert_array_equal(theirs[key], mine[key], err_msg=key)
        np.testing.assert_array_equal(theirs["infos"]["voltage"], mine["infos"]["voltage"])


def test_minari_loads_it_directly_and_recovers_our_env():
    rng = np.random.default_rng(1)
    ds.write_dataset("ctrlbox/stabilize/m-v0", [fake_episode(rng, 5)], "stabilize", "lqr", "expert")
    data = minari.load_dataset("ctrlbox/stabilize/m-v0")
    assert data.total_episodes == 1 and data.total_steps == 5
    assert "ctrlbox/stabilize/m-v0" in minari.list_local_datasets()
    env = data.recover_environment()
    assert env.spec.id == "ctrlbox/FurutaStabilize-v0"
    assert isinstance(env.unwrapped, FurutaEnv) and env.unwrapped.task.name == "stabilize"
    assert env.observation_space == data.observation_space
    episode = next(data.iterate_episodes())
    assert episode.infos["x"].shape == (6, 4)


def test_tq_and_return_stats_from_known_returns():
    rng = np.random.default_rng(2)
    # Returns 1.0, 2.0 and 4.5: mean 2.5; TQ places it between swing-up's random policy (0.0022)
    # and the most a swing-up episode returns (1500 steps × 0.004 = 6).
    eps = [fake_episode(rng, 10, reward_value=v / 10) for v in (1.0, 2.0, 4.5)]
    ds.write_dataset("ctrlbox/swingup/tq-v0", eps, "swingup", "ppo", "replay")
    (row,) = ds.list_datasets()
    assert (row.id, row.task, row.behavior, row.quality) == (
        "ctrlbox/swingup/tq-v0",
        "swingup",
        "ppo",
        "replay",
    )
    assert (row.episodes, row.steps) == (3, 30)
    assert row.return_mean == pytest.approx(2.5)
    assert row.return_std == pytest.approx(np.std([1.0, 2.0, 4.5]))
    assert row.tq == pytest.approx((2.5 - 0.0022) / (6.0 - 0.0022))
    assert ds.trajectory_quality([], "swingup") != ds.trajectory_quality([], "swingup")  # NaN


def test_a_failed_write_leaves_nothing_behind(minari_root, monkeypatch):
    import minari.dataset._storages.arrow_storage as arrow

    rng = np.random.default_rng(3)
    ds.write_dataset("ctrlbox/swingup/old-v0", [fake_episode(rng, 5)], "swingup", "lqr", "expert")
    real_write = arrow.ds.write_dataset
    calls = []

    def failing_write(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return real_write(*args, **kwargs)

    monkeypatch.setattr(arrow.ds, "write_dataset", failing_write)
    episodes = [fake_episode(rng, 5) for _ in range(3)]
    with pytest.raises(RuntimeError, match="disk full"):
        ds.write_dataset("ctrlbox/swingup/new-v0", episodes, "swingup", "lqr", "expert")
    assert not (minari_root / "ctrlbox" / "swingup" / "new-v0").exists()
    # An overwrite that fails keeps the old dataset whole.
    calls.clear()
    with pytest.raises(RuntimeError, match="disk full"):
        ds.write_dataset(
            "ctrlbox/swingup/old-v0", episodes, "swingup", "lqr", "expert", overwrite=True
        )
    assert [r.id for r in ds.list_datasets()] == ["ctrlbox/swingup/old-v0"]
    assert list(minari.list_local_datasets()) == ["ctrlbox/swingup/old-v0"]
    assert len(ds.load_episodes("ctrlbox/swingup/old-v0")) == 1
    assert not [p for p in minari_root.iterdir() if p.name.startswith(".")]


def test_existing_id_refused_unless_overwrite():
    rng = np.random.default_rng(4)
    ds.write_dataset("ctrlbox/swingup/x-v0", [fake_episode(rng, 5)], "swingup", "lqr", "expert")
    with pytest.raises(ds.DatasetExistsError, match="exists"):
        ds.write_dataset("ctrlbox/swingup/x-v0", [fake_episode(rng, 5)], "swingup", "lqr", "expert")
    two = [fake_episode(rng, 5), fake_episode(rng, 6)]
    ds.write_dataset("ctrlbox/swingup/x-v0", two, "swingup", "lqr", "expert", overwrite=True)
    assert len(ds.load_episodes("ctrlbox/swingup/x-v0")) == 2
    assert minari.load_dataset("ctrlbox/swingup/x-v0").total_steps == 11


def test_unknown_id_lists_the_existing_ones_and_corruption_is_reported(minari_root):
    rng = np.random.default_rng(5)
    ds.write_dataset("ctrlbox/swingup/a-v0", [fake_episode(rng, 5)], "swingup", "lqr", "expert")
    ds.write_dataset("ctrlbox/swingup/b-v0", [fake_episode(rng, 5)], "swingup", "lqr", "expert")
    with pytest.raises(ds.DatasetNotFoundError, match="ctrlbox/swingup/a-v0, ctrlbox/swingup/b-v0"):
        ds.load_episodes("ctrlbox/swingup/nope-v0")
    with pytest.raises(ds.DatasetError, match="invalid dataset id"):
        ds.dataset_id_for("swingup", "bad name!")
    with pytest.raises(ds.DatasetError, match="only letters, digits, '-' and '_'"):
        ds.dataset_id_for("swingup", "noise0.5")  # the message says what a name may hold
    assert ds.dataset_id_for("swingup", "ppo-expert") == "ctrlbox/swingup/ppo-expert-v0"
    assert ds.dataset_id_for("swingup", "ppo-expert-v3") == "ctrlbox/swingup/ppo-expert-v3"
    for arrow_file in (minari_root / "ctrlbox/swingup/a-v0/data").rglob("*.arrow"):
        arrow_file.unlink()
    with pytest.raises(ds.DatasetError, match="corrupt"):
        ds.load_episodes("ctrlbox/swingup/a-v0")
    (minari_root / "ctrlbox/swingup/b-v0/data/metadata.json").write_text("{not json")
    rows = {r.id: r for r in ds.list_datasets()}
    assert rows["ctrlbox/swingup/b-v0"].error and "corrupt" in rows["ctrlbox/swingup/b-v0"].error


def test_classical_expert_swings_up_and_noise_is_the_added_gaussian():
    clean = col.collect_classical("swingup", "energy+lqr", 4, seed=0, batch_size=4)
    assert all(e.episode_return > 5 for e in clean)
    sigma = 0.3
    noisy = col.collect_classical("swingup", "energy+lqr", 4, seed=0, action_noise=sigma)
    assert all(e.episode_return > 5 for e in noisy)
    assert all(e.switches for e in noisy)  # the handover's switches pass through the wrapper
    # Replaying the controller on the states the noisy run saw gives the commands without noise.
    ctrl = make_controller("energy+lqr", ControlContext(model=FurutaModel(), dt=0.004))
    ctrl.reset(len(noisy))
    est = np.stack([e.estimates for e in noisy])  # (B, T, 4)
    acts = np.stack([e.actions for e in noisy])
    noise = np.stack([acts[:, t] - ctrl(est[:, t]) for t in range(est.shape[1])], axis=1)
    assert np.std(noise) == pytest.approx(sigma, rel=0.05)
    assert abs(np.mean(noise)) < 0.02
    assert not np.allclose(acts[:, 0], np.stack([e.actions for e in clean])[:, 0])


def test_intended_labels_are_the_expert_commands_on_the_noisy_states():
    # 5 episodes in batches of 2, 2 and 1: every episode must get its own batch's commands.
    kw = dict(seed=3, action_noise=0.5, batch_size=2, show_progress=False)
    applied = col.collect_classical("stabilize", "lqr", 5, **kw)
    intended = col.collect_classical("stabilize", "lqr", 5, action_labels="intended", **kw)
    for a, i in zip(applied, intended, strict=True):
        np.testing.assert_array_equal(a.states, i.states)  # the same noisy run
        np.testing.assert_array_equal(a.rewards, i.rewards)  # charged for the applied command
        ctrl = make_controller("lqr", ControlContext(model=FurutaModel(), dt=0.004))
        ctrl.reset(1)
        expert = np.array([ctrl(x[None])[0] for x in i.estimates])
        np.testing.assert_allclose(i.actions, expert, rtol=0, atol=1e-12)
        assert np.std(a.actions - i.actions) == pytest.approx(0.5, rel=0.1)
    with pytest.raises(ValueError, match="valid: applied, intended"):
        col.collect_classical("stabilize", "lqr", 1, action_labels="clean")


def test_tiny_ppo_replay_counts_every_transition_and_policy_reloads(tmp_path):
    cfg = ppo.PPOConfig(n_envs=2, n_steps=1536, batch_size=256, n_epochs=1)
    policy, replay = ppo.train_ppo("swingup", 3072, 0, tmp_path / "pol", cfg, show_progress=False)
    info = ppo.read_policy_info(tmp_path / "pol")
    assert info["timesteps_seen"] == 3072
    assert sum(len(e["rewards"]) for e in replay) == 3072
    # Each env ran one full episode (truncated at the horizon) and the start of the next (cut off).
    assert sorted(len(e["rewards"]) for e in replay) == [36, 36, 1500, 1500]
    for e in replay:
        assert e["truncations"][-1] and not e["terminations"].any()
        np.testing.assert_array_equal(e["observations"], observation(e["states"]))
        np.testing.assert_allclose(e["rewards"], reward(e["states"][:-1], e["actions"], 0.004))
        assert np.all(np.abs(e["actions"]) <= 5.0)
        assert np.allclose(e["infos"]["sampled_action"][1:].clip(-5, 5), e["actions"])
    assert all(np.abs(e["states"][0]).max() < 0.1 for e in replay)  # every episode starts hanging
    ds.write_dataset("ctrlbox/swingup/ppo-replay-v0", replay, "swingup", "ppo", "replay")
    assert minari.load_dataset("ctrlbox/swingup/ppo-replay-v0").total_steps == 3072

    loaded = ppo.load_ppo_policy(tmp_path / "pol")
    obs = observation(np.random.default_rng(0).normal(size=(64, 4)) * [1, 3, 5, 10])
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], policy.predict(obs, deterministic=True)[0]
    )
    expert = ppo.collect_ppo_expert(loaded, "swingup", 2, seed=0, show_progress=False)
    assert [e.steps for e in expert] == [1500, 1500]


def test_commands_collect_and_list(tmp_path):
    app = _cli()
    runner = CliRunner()
    args = ["collect", "--task", "stabilize", "--behavior", "lqr", "--episodes", "3"]
    summary = _collected(runner.invoke(app, [*args, "--name", "lqr-test", "--json"]))
    assert summary["id"] == "ctrlbox/stabilize/lqr-test-v0" and summary["episodes"] == 3
    assert summary["return_mean"] > 5.9
    res = runner.invoke(app, [*args, "--name", "lqr-test"])
    assert res.exit_code == 2 and "exists" in res.output
    res = runner.invoke(app, ["collect", "--behavior", "nope", "--name", "x", "--episodes", "1"])
    assert res.exit_code == 2 and "energy+lqr" in res.output and "lqr" in res.output
    res = runner.invoke(app, [*args, "--name", "z", "--action-labels", "intended"])
    assert res.exit_code == 2 and "--action-noise" in res.output
    res = runner.invoke(app, ["collect", "--behavior", "lqr", "--quality", "replay", "--name", "y"])
    assert res.exit_code == 2 and "ppo" in res.output
    res = runner.invoke(app, ["datasets", "--json"])
    assert res.exit_code == 0, res.output
    (row,) = json.loads(res.stdout)
    assert row["id"] == "ctrlbox/stabilize/lqr-test-v0" and row["tq"] == pytest.approx(
        summary["tq"]
    )
    for columns in ("80", "200"):  # an 80-column terminal shows the whole id and every number
        res = runner.invoke(app, ["datasets"], env={"COLUMNS": columns})
        assert res.exit_code == 0, res.output
        assert "ctrlbox/stabilize/lqr-test-v0" in res.output and "…" not in res.output
        assert f"{summary['tq']:.3f}" in res.output and "lqr" in res.output
        assert max(len(line) for line in res.output.splitlines()) <= int(columns)


def test_a_noisy_dataset_is_described_with_its_noise_not_as_expert_data():
    rng = np.random.default_rng(7)
    noisy = {"action_noise": 0.5, "action_labels": "applied"}
    eps = [fake_episode(rng, 5), fake_episode(rng, 6)]
    ds.write_dataset("ctrlbox/stabilize/noisy-v0", eps, "stabilize", "lqr", "expert", noisy)
    intended = {"action_noise": 0.5, "action_labels": "intended"}
    ds.write_dataset("ctrlbox/stabilize/dart-v0", eps, "stabilize", "lqr", "expert", intended)
    ds.write_dataset("ctrlbox/stabilize/clean-v0", eps, "stabilize", "lqr", "expert")
    described = {
        dataset_id: minari.load_dataset(dataset_id).storage.metadata["description"]
        for dataset_id in ("ctrlbox/stabilize/noisy-v0", "ctrlbox/stabilize/dart-v0")
    }
    assert described["ctrlbox/stabilize/noisy-v0"].startswith("data of lqr with 0.5 V action noise")
    assert "expert" not in described["ctrlbox/stabilize/noisy-v0"]
    assert "(intended labels)" in described["ctrlbox/stabilize/dart-v0"]
    clean = minari.load_dataset("ctrlbox/stabilize/clean-v0").storage.metadata["description"]
    assert clean.startswith("expert data of lqr on the ctrlbox task stabilize")
    rows = {row.id: row for row in ds.list_datasets()}
    assert rows["ctrlbox/stabilize/noisy-v0"].behavior == "lqr"  # the registered name stays
    assert rows["ctrlbox/stabilize/noisy-v0"].behavior_label == "lqr with 0.5 V action noise"
    assert rows["ctrlbox/stabilize/clean-v0"].behavior_label == "lqr"
    app = _cli()
    for columns in ("80", "200"):
        res = CliRunner().invoke(app, ["datasets"], env={"COLUMNS": columns})
        assert res.exit_code == 0, res.output
        # a narrow table wraps the label under the id, in the id's column (the numbers' column
        # may hold a std beside it)
        width = max(len(i) for i in rows) if columns == "80" else None
        words = " ".join(" ".join(line[:width].split()) for line in res.output.splitlines())
        assert "lqr with 0.5 V action noise (intended labels)" in words, res.output
        assert "ctrlbox/stabilize/noisy-v0" in res.output and "…" not in res.output
        assert max(len(line) for line in res.output.splitlines()) <= int(columns)


def test_writing_many_episodes_shows_its_progress_and_keeps_minaris_metadata(monkeypatch, capsys):
    """The episodes are written one at a time behind a progress bar (off a terminal: lines),
    and Minari's size and counts are those of the whole dataset."""
    monkeypatch.setenv("CTRLBOX_PROGRESS_EVERY_S", "0")
    rng = np.random.default_rng(8)
    eps = [fake_episode(rng, 4 + i % 3) for i in range(30)]
    ds.write_dataset("ctrlbox/swingup/many-v0", eps, "swingup", "lqr", "expert", show_progress=True)
    err = capsys.readouterr().err
    assert "writing episodes: 100% (30/30)" in err and " left" in err, err
    assert "reading it back" in err
    data = minari.load_dataset("ctrlbox/swingup/many-v0")
    assert data.total_episodes == 30 and data.total_steps == sum(len(e["rewards"]) for e in eps)
    # measured once, at the end: what Minari's own measure gives for the finished folder
    assert data.storage.metadata["dataset_size"] == data.storage.get_size()
    back = ds.load_episodes("ctrlbox/swingup/many-v0")
    np.testing.assert_array_equal(back[29]["actions"], eps[29]["actions"])


def test_collect_on_a_rigs_parameters_records_them_and_its_data_obey_that_plant(tmp_path):
    """`collect --params rig.toml`: the expert runs on that rig's plant (and is designed on it),
    the dataset says which, and its transitions are that plant's: each next state is the rig's
    model stepped from the state with the voltage the plant got, not the paper's rig's."""
    from ctrlbox import FurutaParams

    rig = tmp_path / "rig.toml"
    rig.write_text("Mp = 0.030\nLp = 0.16\nCr = 0.002\n")
    app = _cli()
    runner = CliRunner()
    args = ["collect", "--task", "stabilize", "--behavior", "lqr", "--episodes", "2"]
    res = runner.invoke(app, [*args, "--name", "rig-data", "--params", str(rig)])
    assert res.exit_code == 0, res.output
    meta = ds.dataset_info("ctrlbox/stabilize/rig-data-v0")
    assert meta["params_source"] == "rig.toml"
    assert (meta["params"]["Mp"], meta["params"]["Lp"], meta["params"]["Cr"]) == (0.03, 0.16, 0.002)
    rig_model = FurutaModel(FurutaParams.preset(rig), backend="vm")
    paper_model = FurutaModel(backend="vm")
    (ep, _) = ds.load_episodes("ctrlbox/stabilize/rig-data-v0")
    x, volts = ep["states"], ep["infos"]["voltage"][1:, 0]
    for t in range(0, len(volts), 50):
        stepped = np.asarray(rig_model.step(x[t], volts[t], 0.004)).reshape(-1)
        np.testing.assert_allclose(stepped, x[t + 1], rtol=0, atol=1e-9)
    off = [
        np.abs(np.asarray(paper_model.step(x[t], volts[t], 0.004)).reshape(-1) - x[t + 1]).max()
        for t in range(0, 200, 50)
    ]
    assert max(off) > 1e-6  # the paper's rig would have moved otherwise
    # the default plant is recorded too; a gym task and a bad file are refused in one line
    res = runner.invoke(app, [*args, "--name", "paper-data"])
    assert res.exit_code == 0, res.output
    assert ds.dataset_info("ctrlbox/stabilize/paper-data-v0")["params_source"] == "paper"
    res = runner.invoke(app, [*args, "--task", "pendulum", "--name", "g", "--params", str(rig)])
    assert res.exit_code == 2 and "gymnasium environment" in res.output
    rig.write_text("Mp = -1\n")
    res = runner.invoke(app, [*args, "--name", "bad", "--params", str(rig)])
    assert res.exit_code == 2 and "rig.toml:1: Mp must be > 0" in res.output


def test_the_random_policy_collects_random_data_whose_tq_is_zero():
    """--behavior random collects D4RL's third kind (quality random by default), and its TQ, the
    random policy's own return placed on the task's scale, is ~0 (20 episodes: TQ's standard
    error ~0.007); random quality with another behaviour, or the reverse, is refused."""
    app = _cli()
    runner = CliRunner()
    args = ["collect", "--task", "stabilize", "--behavior", "random", "--episodes", "20"]
    summary = _collected(runner.invoke(app, [*args, "--name", "rnd", "--json"]))
    assert summary["quality"] == "random" and summary["behavior"] == "random"
    assert abs(summary["tq"]) < 0.04, summary
    # a long id (42 characters, as the grid's) and every number still fit an 80-column terminal
    res = runner.invoke(app, [*args, "--name", "grid-rnd-n05-intended", "--json"])
    long_id = _collected(res)["id"]
    assert len(long_id) == 42, long_id
    res = runner.invoke(app, ["datasets"], env={"COLUMNS": "80"})
    assert res.exit_code == 0 and long_id in res.output and "…" not in res.output, res.output
    assert f"{summary['return_mean']:.3f}" in res.output and f"{summary['tq']:.3f}" in res.output
    assert max(len(line) for line in res.output.splitlines()) <= 80
    res = runner.invoke(app, [*args, "--name", "rnd2", "--quality", "expert"])
    assert res.exit_code == 2 and "--quality random goes with --behavior random" in res.output
    res = runner.invoke(app, ["collect", "--behavior", "lqr", "--quality", "random", "--name", "q"])
    assert res.exit_code == 2 and "--behavior random" in res.output
