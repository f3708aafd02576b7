"""Packed training against the lone cell: the same batches, the same losses step by step (to
float rounding), the same returns; checkpoints that the lone trainer resumes; a killed pack that
resumes. The reference is always ``train()``, the path ``ctrlbox train`` runs, on tiny models."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from clitools import ctrlbox

# Relative difference of a pack member's loss from the lone cell's, at every step. Measured on
# this CPU (fp32): at most 1.4e-5 (BC), 1.5e-6 (DT), 5.3e-6 (DLSTM) over 40 steps; the batched
# matmul's weight gradient rounds differently from the lone matmul's in the last bits, and Adam
# carries that on. A wrong dropout mask or batch moves the loss by 1e-2 or more from step 1.
LOSS_RTOL = 1e-4
# Options that make every model small and give each dropout a mask to draw (DLSTM's inter-layer
# dropout needs 2 layers; BC's default has no dropout).
OPTIONS = {
    "dt": {"hidden": 16, "n_layer": 2, "K": 4},
    "dlstm": {"hidden": 16, "n_layer": 2, "K": 4},
    "bc": {"hidden": 16, "n_layer": 2, "K": 4, "dropout": 0.1},
}
SEEDS = (0, 1, 2)


def config(dataset, out, model, seed, **kw):
    from ctrlbox.learned.train import TrainConfig

    base = dict(
        model=model,
        dataset=dataset,
        out=str(out),
        epochs=2,
        steps_per_epoch=20,
        batch_size=8,
        lr=3e-3,
        warmup_steps=5,
        eval_episodes=4,
        seed=seed,
        precision="fp32",
        model_options=dict(OPTIONS[model]),
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture
def batches(monkeypatch):
    """Every batch each WindowSampler draws, by the seed it was made with (a digest of the five
    arrays a batch)."""
    from ctrlbox.learned.sampling import WindowSampler

    drawn: dict[int, list[str]] = {}
    init, batch = WindowSampler.__init__, WindowSampler.batch

    def recording_init(self, trajectories, K, norm, max_ep_len, seed=0):
        init(self, trajectories, K, norm, max_ep_len, seed)
        self._test_seed = seed

    def recording_batch(self, batch_size):
        arrays = batch(self, batch_size)
        digest = hashlib.sha256(b"".join(a.tobytes() for a in arrays)).hexdigest()
        drawn.setdefault(self._test_seed, []).append(digest)
        return arrays

    monkeypatch.setattr(WindowSampler, "__init__", recording_init)
    monkeypatch.setattr(WindowSampler, "batch", recording_batch)
    return drawn


def lone_runs(dataset, tmp_path, model, batches, seeds=SEEDS, **kw):
    from ctrlbox.learned.train import train

    out = {}
    for seed in seeds:
        losses: list[float] = []
        curve = train(
            config(dataset, tmp_path / f"lone{seed}", model, seed, **kw),
            on_step=lambda step, loss, losses=losses: losses.append(loss),
        )
        out[seed] = (np.array(losses), curve, list(batches.pop(seed)))
    return out


def rel(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))


@pytest.mark.parametrize("model", ["dt", "dlstm", "bc"])
def test_a_pack_member_trains_as_the_lone_cell(dataset, tmp_path, model, batches):
    from ctrlbox.learned.checkpoint import load_checkpoint
    from ctrlbox.learned.pack import train_pack

    one = {"epochs": 1, "steps_per_epoch": 30}  # (two epochs: the resume test below)
    lone = lone_runs(dataset, tmp_path, model, batches, **one)
    steps: list[list[float]] = []
    curves = train_pack(
        [config(dataset, tmp_path / "pack" / f"s{s}", model, s, **one) for s in SEEDS],
        on_step=lambda step, losses: steps.append(losses),
    )
    packed = np.array(steps)  # (steps, members)
    assert packed.shape == (30, 3)
    for k, seed in enumerate(SEEDS):
        losses, curve, drawn = lone[seed]
        assert batches[seed] == drawn  # the same batches, in the same order
        assert rel(packed[:, k], losses).max() <= LOSS_RTOL, (seed, rel(packed[:, k], losses))
        # the control: another seed's lone losses are far outside that bound
        other = lone[SEEDS[(k + 1) % len(SEEDS)]][0]
        assert rel(packed[:, k], other).max() > 100 * LOSS_RTOL
        # evaluation: the same episodes, returns within their standard error
        a, b = np.array(curves[k][-1]["returns"]), np.array(curve[-1]["returns"])
        assert abs(a.mean() - b.mean()) <= b.std(ddof=1) / np.sqrt(len(b))
        assert [r["pack_size"] for r in curves[k]] == [3]
        for row in curves[k]:  # its share of the pack's CPU time
            assert row["train_cpu_seconds"] == pytest.approx(row["pack_train_cpu_seconds"] / 3)
        # the checkpoint is a standard one, with the lone model's keys and shapes
        alone, _, meta = load_checkpoint(tmp_path / f"lone{seed}")
        member, _, member_meta = load_checkpoint(tmp_path / "pack" / f"s{seed}")
        assert member_meta["step"] == meta["step"] == 30
        assert member_meta["train_config"]["seed"] == seed
        for (name, x), (other_name, y) in zip(
            alone.state_dict().items(), member.state_dict().items(), strict=True
        ):
            assert name == other_name and x.shape == y.shape
            assert float((x - y).abs().max()) <= 1e-3 * (1 + float(x.abs().max())), name
        saved = json.loads((tmp_path / "pack" / f"s{seed}" / "learning_curve.json").read_text())
        assert saved == curves[k]


def test_dropout_masks_are_the_members_own(dataset, tmp_path, batches, monkeypatch):
    """The control for dropout: with masks drawn from other generators than the lone cell's,
    the same comparison fails (so it is the masks the test above checks, not only the weights)."""
    import torch

    from ctrlbox.learned import pack

    one = {"epochs": 1}
    lone = lone_runs(dataset, tmp_path, "dt", batches, seeds=(0,), **one)
    members = pack.Members.__init__

    def other_generators(self, generators):
        members(self, [torch.Generator().manual_seed(1234 + i) for i in range(len(generators))])

    monkeypatch.setattr(pack.Members, "__init__", other_generators)
    steps: list[list[float]] = []
    pack.train_pack(
        [config(dataset, tmp_path / f"s{s}", "dt", s, **one) for s in (0, 1)],
        on_step=lambda step, losses: steps.append(losses),
    )
    assert rel(np.array(steps)[:, 0], lone[0][0]).max() > 100 * LOSS_RTOL


def test_a_member_resumes_alone_and_a_killed_pack_resumes(dataset, tmp_path, batches):
    from ctrlbox.learned.checkpoint import load_checkpoint
    from ctrlbox.learned.pack import train_pack
    from ctrlbox.learned.train import train

    lone = lone_runs(dataset, tmp_path, "dlstm", batches, seeds=(0, 1))
    # one epoch in a pack, the second by the lone trainer (what `ctrlbox train --resume` runs)
    first = [config(dataset, tmp_path / "a" / f"s{s}", "dlstm", s, epochs=1) for s in (0, 1)]
    train_pack(first)
    second: list[float] = []
    train(
        config(dataset, tmp_path / "a" / "s1", "dlstm", 1),
        resume=True,
        on_step=lambda step, loss: second.append(loss),
    )
    assert rel(second, lone[1][0][20:]).max() <= LOSS_RTOL

    # a pack killed after member 0 saved its first epoch, before member 1 did
    def kill(i, row):
        if i == 0 and row["epoch"] == 1:
            raise KeyboardInterrupt

    cfgs = [config(dataset, tmp_path / "b" / f"s{s}", "dlstm", s) for s in (0, 1)]
    with pytest.raises(KeyboardInterrupt):
        train_pack(cfgs, on_epoch=kill)
    assert load_checkpoint(tmp_path / "b" / "s0")[2]["step"] == 20
    steps: list[list[float]] = []
    curves = train_pack(cfgs, resume=True, on_step=lambda step, losses: steps.append(losses))
    # member 1 caught up alone (20 steps), then both trained the second epoch together
    assert [len(s) for s in steps] == [1] * 20 + [2] * 20
    assert rel([s[0] for s in steps[:20]], lone[1][0][:20]).max() <= LOSS_RTOL
    assert rel([s[0] for s in steps[20:]], lone[0][0][20:]).max() <= LOSS_RTOL
    assert rel([s[1] for s in steps[20:]], lone[1][0][20:]).max() <= LOSS_RTOL
    assert [len(c) for c in curves] == [2, 2]
    assert [r["pack_size"] for r in curves[1]] == [1, 2]


def test_members_killed_inside_epochs_at_different_steps_resume_as_a_pack(
    dataset, tmp_path, batches, monkeypatch
):
    """Saved inside an epoch (here after every step), two cells stopped at different steps of
    different epochs: the one behind catches up alone across its epoch's end, then both go on
    together, and every loss and epoch row is the uninterrupted lone cell's."""
    from ctrlbox.learned.pack import saved_steps, train_pack
    from ctrlbox.learned.train import train

    lone = lone_runs(dataset, tmp_path, "dt", batches, seeds=(0, 1))
    monkeypatch.setenv("CTRLBOX_CHECKPOINT_EVERY_S", "0")
    cfgs = [config(dataset, tmp_path / "p" / f"s{s}", "dt", s) for s in (0, 1)]
    for cfg, stop in zip(cfgs, (27, 7), strict=True):

        def kill(n, loss, stop=stop):
            if n == stop:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            train(cfg, on_step=kill)
    assert [saved_steps(c) for c in cfgs] == [26, 6]
    steps: list[list[float]] = []
    curves = train_pack(cfgs, resume=True, on_step=lambda step, losses: steps.append(losses))
    assert [len(s) for s in steps] == [1] * 20 + [2] * 14  # s1 from 6 to 26, then both
    assert rel([s[0] for s in steps[:20]], lone[1][0][6:26]).max() <= LOSS_RTOL
    assert rel([s[0] for s in steps[20:]], lone[0][0][26:]).max() <= LOSS_RTOL
    assert rel([s[1] for s in steps[20:]], lone[1][0][26:]).max() <= LOSS_RTOL
    for curve, seed in zip(curves, (0, 1), strict=True):
        ref = lone[seed][1]
        assert [r["epoch"] for r in curve] == [1, 2]
        assert rel([r["loss"] for r in curve], [r["loss"] for r in ref]).max() <= LOSS_RTOL
    assert [r["pack_size"] for r in curves[1]] == [1, 2]


def test_cells_that_differ_in_budget_are_refused_as_a_pack(dataset, tmp_path):
    from ctrlbox.learned.pack import PackError, train_pack

    cfgs = [
        config(dataset, tmp_path / "s0", "bc", 0),
        config(dataset, tmp_path / "s1", "bc", 1, lr=1e-3),
    ]
    with pytest.raises(PackError, match="share lr"):
        train_pack(cfgs)


def test_train_seeds_writes_a_checkpoint_a_seed_and_refuses_bad_seeds(dataset, tmp_path):
    base = ["train", "--model", "bc", "--dataset", dataset, "--out", str(tmp_path / "runs")]
    small = ["--epochs", "1", "--steps-per-epoch", "5", "--warmup-steps", "2"]
    small += ["--eval-episodes", "1", "--model-option", "hidden=8", "--model-option", "K=4"]
    p = ctrlbox(*base, *small, "--seeds", "3,5")
    assert p.returncode == 0, p.stderr
    rows = json.loads(p.stdout.splitlines()[-1])
    assert [(r["seed"], r["pack_size"]) for r in rows] == [(3, 2), (5, 2)]
    for seed in (3, 5):
        meta = json.loads((tmp_path / "runs" / f"s{seed}" / "config.json").read_text())["meta"]
        assert meta["train_config"]["seed"] == seed and meta["step"] == 5
    for seeds, message in [
        ("0,x", "--seeds takes integers separated by commas (e.g. 0,1,2), got 'x'"),
        ("1,1", "--seeds names seed 1 twice"),
        ("-1", "--seeds: each seed must be in [0, 4294967295], got -1"),
    ]:
        p = ctrlbox(*base, "--seeds", seeds)
        assert p.returncode == 2
        assert [x for x in p.stderr.splitlines() if x.startswith("error:")] == [f"error: {message}"]
        assert "Traceback" not in p.stderr
    p = ctrlbox(*base, "--seeds", "0,1", "--seed", "4")
    assert p.returncode == 2 and "error: give --seed or --seeds, not both" in p.stderr
