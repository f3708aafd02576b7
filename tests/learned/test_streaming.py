"""Streaming DLSTM, the adapter's ring buffers, batched ONNX policies and chunk training.

Each check compares against something written independently here: a straightforward shifting
window (what the adapter did before its ring buffers), torch's own forward over the whole
history, torch's actions for the ONNX graph.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policytools import controller_on as _controller
from policytools import save_small as _save

from ctrlbox.controllers.base import ControllerError
from ctrlbox.learned.export import OnnxPolicy, export_onnx, random_inputs
from ctrlbox.learned.models import make_model
from ctrlbox.learned.sampling import Normalization
from ctrlbox.tasks import get_task


def _states(steps, batch, seed=0):
    """A wandering trajectory of Furuta states (B, 4) a step, and rewards."""
    rng = np.random.default_rng(seed)
    x = np.array([[0.05, np.pi - 0.05, 0.1, -0.1]]) + 0.05 * rng.standard_normal((batch, 4))
    xs, rewards = [], []
    for _ in range(steps):
        x = x + 0.05 * rng.standard_normal(x.shape)
        xs.append(x.copy())
        rewards.append(rng.uniform(0.0, 0.004, batch))
    return xs, rewards


class ShiftingWindow:
    """The window as the adapter kept it before the ring buffers: five (B, K, ...) arrays shifted
    left every step, the newest step written at the end, the model asked for its action."""

    def __init__(self, model, config, meta, batch, return_scale=1.0):
        self.model, self.K = model, config.K
        self.max_ep_len = getattr(config, "max_ep_len", 1 << 30)
        self.norm = Normalization.from_json({**meta, "return_scale": return_scale})
        self.task = get_task("stabilize")
        B, K = batch, self.K
        self.s = np.zeros((B, K, 6), np.float32)
        self.a = np.zeros((B, K, 1), np.float32)
        self.g = np.zeros((B, K, 1), np.float32)
        self.ts = np.zeros((B, K), np.int64)
        self.m = np.zeros((B, K), np.float32)
        self.rtg = np.full(B, meta["target_return"], np.float32)
        self.t = 0

    def __call__(self, x, reward):
        if self.t > 0:
            self.rtg -= np.asarray(reward, np.float32)
        for buf in (self.s, self.a, self.g, self.ts, self.m):
            buf[:, :-1] = buf[:, 1:].copy()
        self.s[:, -1] = self.norm.states(self.task.observation(x))
        self.a[:, -1] = 0.0
        self.g[:, -1, 0] = self.rtg
        self.ts[:, -1] = min(self.t, self.max_ep_len - 1)
        self.m[:, -1] = 1.0
        with torch.no_grad():
            args = [torch.from_numpy(v) for v in (self.s, self.a, self.g, self.ts, self.m)]
            action = self.model.act(*args).numpy()
        self.a[:, -1] = action
        self.t += 1
        return action[:, 0].astype(float)


@pytest.mark.parametrize("kind", ["dt", "dlstm", "bc"])
def test_ring_buffers_give_exactly_the_shifting_windows_actions(tmp_path, kind):
    folder = _save(tmp_path / kind, kind, K=8)
    ctrl = _controller(folder, kind, streaming=False)
    ctrl.reset(3)
    ref = ShiftingWindow(ctrl.model, ctrl.config, ctrl.meta, 3)
    xs, rewards = _states(30, 3)  # longer than K: the ring wraps several times
    prev = np.zeros(3)
    for x, r in zip(xs, rewards, strict=True):
        got, want = ctrl(x, prev), ref(x, prev)
        np.testing.assert_array_equal(got, want)
        prev = r
    assert np.ptp(want) > 0 and ctrl._t == 30


def test_a_reset_clears_the_ring(tmp_path):
    folder = _save(tmp_path / "dt", "dt", K=6)
    ctrl = _controller(folder, "dt")
    xs, _ = _states(15, 1)
    ctrl.reset(1)
    first = [ctrl(x, np.zeros(1)) for x in xs]
    ctrl.reset(1)
    again = [ctrl(x, np.zeros(1)) for x in xs]
    np.testing.assert_array_equal(first, again)


def _run(ctrl, xs, rewards, batch):
    ctrl.reset(batch)
    out, prev = [], np.zeros(batch)
    for x, r in zip(xs, rewards, strict=True):
        out.append(ctrl(x, prev))
        prev = r
    return np.array(out)  # (T, B)


@pytest.mark.parametrize("timestep_init", ["none", 0.02])
def test_streaming_equals_the_window_on_the_first_k_steps_then_differs(tmp_path, timestep_init):
    K, T = 8, 40
    folder = _save(tmp_path / "d", "dlstm", K=K, timestep_init=timestep_init)
    xs, rewards = _states(T, 4)
    window = _run(_controller(folder, "dlstm", streaming=False), xs, rewards, 4)
    stream = _run(_controller(folder, "dlstm", streaming=True), xs, rewards, 4)
    # The first K windows start at the episode start: the same tokens from the same zero state.
    # (To float rounding: windows run through oneDNN, streaming through ATen's LSTM kernels;
    # they differ by ~3e-5 V here, against ~5e-2 V once the window forgets.)
    np.testing.assert_allclose(stream[:K], window[:K], rtol=0, atol=1e-4)
    # From step K on the window has dropped the episode's first step; streaming has not.
    assert np.abs(stream[K:] - window[K:]).max() > 1e-2


def test_with_a_window_longer_than_the_episode_streaming_equals_it_at_every_step(tmp_path):
    # The difference after K is the window forgetting, nothing else: a window that never fills
    # keeps the whole history and agrees with streaming all along.
    T = 40
    folder = _save(tmp_path / "d", "dlstm", K=T)
    xs, rewards = _states(T, 2, seed=3)
    window = _run(_controller(folder, "dlstm", streaming=False), xs, rewards, 2)
    stream = _run(_controller(folder, "dlstm", streaming=True), xs, rewards, 2)
    np.testing.assert_allclose(stream, window, rtol=0, atol=1e-4)


def test_streaming_equals_the_lstm_over_the_whole_history(tmp_path):
    # Independent of the adapter's window: the model's forward over the episode's whole token
    # sequence (one LSTM pass from zero state) gives the action at every step.
    T = 25
    folder = _save(tmp_path / "d", "dlstm", K=8)
    ctrl = _controller(folder, "dlstm", streaming=True)
    xs, rewards = _states(T, 2, seed=5)
    stream = _run(ctrl, xs, rewards, 2)
    norm = Normalization.from_json(ctrl.meta)
    task = get_task("stabilize")
    s = np.stack([norm.states(task.observation(x)) for x in xs], axis=1)  # (B, T, 6)
    rtg = 5.9 - np.concatenate([np.zeros((1, 2)), np.cumsum(rewards[:-1], axis=0)])  # (T, B)
    with torch.no_grad():
        full = ctrl.model(
            torch.from_numpy(s),
            torch.from_numpy(stream.T[..., None].astype(np.float32)),
            torch.from_numpy(rtg.T[..., None].astype(np.float32)),
            torch.arange(T)[None].repeat(2, 1),
            torch.ones(2, T),
        )[..., 0].numpy()  # (B, T)
    np.testing.assert_allclose(stream, full.T, rtol=0, atol=1e-4)


def test_streaming_after_a_reset_starts_from_zero_state(tmp_path):
    folder = _save(tmp_path / "d", "dlstm", K=8)
    ctrl = _controller(folder, "dlstm", streaming=True)
    xs, rewards = _states(20, 2)
    first = _run(ctrl, xs, rewards, 2)
    assert ctrl._hc is not None
    ctrl.reset(2)
    assert ctrl._hc is None and ctrl._prev_action is None
    again = _run(ctrl, xs, rewards, 2)
    np.testing.assert_array_equal(first, again)
    # and a fresh controller (zero state by construction) agrees
    np.testing.assert_array_equal(first, _run(_controller(folder, "dlstm", streaming=True), xs,
                                              rewards, 2))  # fmt: skip


@pytest.mark.parametrize(
    ("kind", "options", "message"),
    [
        ("dt", {}, "Decision LSTM mode"),
        ("bc", {}, "Decision LSTM mode"),
        ("dlstm", {"compat": "release"}, "recurs across the batch"),
    ],
)
def test_streaming_is_refused_where_there_is_no_state_to_carry(tmp_path, kind, options, message):
    folder = _save(tmp_path / kind, kind, K=4, **options)
    with pytest.raises(ControllerError, match=message) as info:
        _controller(folder, kind, streaming=True)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("timestep_init", ["none", 0.02])
def test_streaming_through_onnx_runtime_gives_torchs_actions(tmp_path, timestep_init):
    folder = _save(tmp_path / "d", "dlstm", K=4, timestep_init=timestep_init)
    xs, rewards = _states(30, 3, seed=4)
    want = _run(_controller(folder, "dlstm", streaming=True), xs, rewards, 3)
    ctrl = _controller(folder, "dlstm", streaming=True, runtime="onnx")  # no export needed
    got = _run(ctrl, xs, rewards, 3)
    assert ctrl._stream_onnx is not None and isinstance(ctrl._hc[0], np.ndarray)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    again = _run(ctrl, xs, rewards, 3)  # a reset starts ONNX Runtime's episode at zero state too
    np.testing.assert_array_equal(again, got)


@pytest.mark.parametrize("kind", ["dt", "dlstm", "bc"])
def test_the_batched_onnx_policy_equals_torch_on_a_batch_of_different_paddings(tmp_path, kind):
    folder = _save(tmp_path / kind, kind, K=6)
    policy = OnnxPolicy(export_onnx(folder, tmp_path / f"{kind}.onnx"))
    assert policy.batched
    model = make_model(kind, hidden=32, n_layer=2, K=6)[0]
    from ctrlbox.learned.checkpoint import load_checkpoint

    model = load_checkpoint(folder)[0].eval()
    inputs = random_inputs(model.config, seed=7, batch=6)
    inputs["attention_mask"][:] = 1.0
    for b, n_pad in enumerate(range(6)):  # 0 .. K-1 padded steps, one window each
        inputs["attention_mask"][b, :n_pad] = 0.0
        inputs["timesteps"][b, :n_pad] = 0
    with torch.no_grad():
        want = model.act(*(torch.from_numpy(v) for v in inputs.values())).numpy()
    got = policy.act(**inputs)
    assert got.shape == (6, 1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    # batch 1 still runs, and each window alone gives its row of the batch
    for b in range(6):
        one = policy.act(**{k: v[b : b + 1] for k, v in inputs.items()})
        np.testing.assert_allclose(one, want[b : b + 1], rtol=0, atol=1e-5)


def test_the_onnx_adapter_gives_torchs_actions_for_a_batch_of_episodes(tmp_path):
    folder = _save(tmp_path / "d", "dlstm", K=8)
    export_onnx(folder, folder / "policy.onnx")
    xs, rewards = _states(20, 5, seed=2)
    want = _run(_controller(folder, "dlstm", streaming=False), xs, rewards, 5)
    got = _run(_controller(folder, "dlstm", streaming=False, runtime="onnx"), xs, rewards, 5)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_chunk_training_runs_and_lowers_the_loss_of_a_tiny_model():
    from ctrlbox.learned.sampling import Trajectory, WindowSampler, fit_normalization
    from ctrlbox.learned.train import train_step

    rng = np.random.default_rng(0)
    trajectories = []
    for _ in range(6):  # actions that depend on the whole history: a running sum of the states
        obs = rng.standard_normal((120, 6)).astype(np.float32)
        actions = np.tanh(np.cumsum(obs[:, :1], axis=0) / 5).astype(np.float32)
        trajectories.append(Trajectory(obs, actions, np.full(120, 0.004, np.float32)))
    norm = fit_normalization(trajectories)
    torch.manual_seed(0)
    model, cfg = make_model("dlstm", hidden=16, n_layer=1, K=5, train_sequence=60)
    assert cfg.sequence_length == 60 and make_model("dlstm")[1].sequence_length == 20
    sampler = WindowSampler(trajectories, cfg.sequence_length, norm, cfg.max_ep_len)
    assert sampler.batch(4)[0].shape == (4, 60, 6)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    eval_batch = WindowSampler(trajectories, 60, norm, cfg.max_ep_len, seed=1).batch(32)
    model.train()

    def loss_now():
        s, a, g, ts, m = (torch.from_numpy(v) for v in eval_batch)
        with torch.no_grad():
            pred = model.eval()(s, a, g, ts, m)
        model.train()
        real = m[..., None]
        return float((((pred - a) ** 2) * real).sum() / real.sum())

    before = loss_now()
    for _ in range(60):
        train_step(model, opt, sched, sampler.batch(8), 1.0)
    after = loss_now()
    assert after < 0.5 * before, (before, after)


def test_train_samples_sequences_of_train_sequence_steps(dataset, tmp_path, monkeypatch):
    # The hook in train(): the sampler's windows are the config's sequence length (K by
    # default, so the paper's recipe is unchanged), and the run trains and evaluates.
    import ctrlbox.learned.sampling as sampling
    from ctrlbox.learned.checkpoint import load_checkpoint
    from ctrlbox.learned.models import make_config
    from ctrlbox.learned.train import TrainConfig, train

    lengths = []
    real = sampling.WindowSampler

    class Spy(real):
        def batch(self, batch_size):
            out = super().batch(batch_size)
            lengths.append(out[0].shape[1])
            return out

    monkeypatch.setattr(sampling, "WindowSampler", Spy)
    common = dict(model="dlstm", dataset=dataset, epochs=1, steps_per_epoch=3, batch_size=4,
                  eval_episodes=1)  # fmt: skip
    tiny = {"hidden": 8, "n_layer": 1, "K": 4}
    train(TrainConfig(out=str(tmp_path / "k"), model_options=tiny, **common))
    assert set(lengths) == {4}
    lengths.clear()
    options = {**tiny, "train_sequence": 30}
    train(TrainConfig(out=str(tmp_path / "long"), model_options=options, **common))
    assert set(lengths) == {30}
    assert load_checkpoint(tmp_path / "long")[1].train_sequence == 30
    assert make_config("dlstm", train_sequence=0).sequence_length == 20
    with pytest.raises(ValueError, match="train_sequence"):
        make_config("dlstm", train_sequence=-1)


def test_bf16_precision_stays_near_fp32_or_is_refused_with_the_reason(tmp_path):
    from ctrlbox.learned.train import bf16_supported

    folder = _save(tmp_path / "d", "dlstm", K=8)
    if not bf16_supported("cpu"):
        with pytest.raises(ControllerError, match="neither AMX nor AVX-512 bf16"):
            _controller(folder, "dlstm", precision="bf16")
        return
    xs, rewards = _states(20, 4)
    fp32 = _run(_controller(folder, "dlstm", streaming=False), xs, rewards, 4)
    bf16 = _run(_controller(folder, "dlstm", streaming=False, precision="bf16"), xs, rewards, 4)
    assert 0 < np.abs(bf16 - fp32).max() < 0.1  # bf16 rounding, not another policy
    with pytest.raises(ControllerError, match="runs on torch"):
        _controller(folder, "dlstm", precision="bf16", runtime="onnx")


def test_full_windows_skip_the_rotation_and_give_the_same_actions():
    # In eval mode a batch without padding skips the two gathers; train mode (dropout 0, so the
    # same function) always rotates: the two must agree, and padded batches still rotate.
    torch.manual_seed(0)
    model, config = make_model("dlstm", hidden=32, n_layer=2, K=6, dropout=0.0)
    full = random_inputs(config, seed=3, n_pad=0, batch=4)
    padded = random_inputs(config, seed=4, batch=4)
    for inputs in (full, padded):
        args = [torch.from_numpy(v) for v in inputs.values()]
        with torch.no_grad():
            fast = model.eval().act(*args)
            rotated = model.train().act(*args)
        torch.testing.assert_close(fast, rotated, rtol=0, atol=1e-6)


def test_a_dlstm_trained_on_long_sequences_streams_by_default_the_rest_keep_the_window(tmp_path):
    folder = _save(tmp_path / "d", "dlstm", K=4, train_sequence=16)
    xs, rewards = _states(12, 2)
    default = _run(_controller(folder, "dlstm"), xs, rewards, 2)
    np.testing.assert_array_equal(
        default, _run(_controller(folder, "dlstm", streaming=True), xs, rewards, 2)
    )
    window = _run(_controller(folder, "dlstm", streaming="false"), xs, rewards, 2)
    assert np.abs(default[-1] - window[-1]).max() > 1e-4  # past K steps the two differ
    # trained on K-step windows, the released DLSTM (no state to carry) and DT keep the window
    assert not _controller(_save(tmp_path / "w", "dlstm", K=4), "dlstm").streaming
    released = _save(tmp_path / "r", "dlstm", K=4, compat="release")
    assert not _controller(released, "dlstm").streaming
    assert not _controller(_save(tmp_path / "t", "dt", K=4), "dt").streaming
    assert _controller(folder, "dlstm", streaming="auto").streaming


def test_a_streaming_value_that_is_not_a_boolean_or_auto_is_refused(tmp_path):
    folder = _save(tmp_path / "d", "dlstm", K=4)
    with pytest.raises(ControllerError, match="streaming must be true, false or auto"):
        _controller(folder, "dlstm", streaming="maybe")


def test_streaming_runs_in_bf16_near_fp32(tmp_path):
    from ctrlbox.learned.train import bf16_supported

    if not bf16_supported("cpu"):
        pytest.skip("bf16 is refused on this CPU (tested above)")
    folder = _save(tmp_path / "d", "dlstm", K=4)
    xs, rewards = _states(12, 2)
    fp32 = _run(_controller(folder, "dlstm", streaming=True), xs, rewards, 2)
    bf16 = _run(_controller(folder, "dlstm", streaming=True, precision="bf16"), xs, rewards, 2)
    assert 0 < np.abs(bf16 - fp32).max() < 0.1  # bf16 rounding, not another policy
