"""The report's probes of a trained cell: window against streaming DLSTM on the same episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctrlbox.analysis.grid.probes import PROBE_SEED, window_vs_streaming
from ctrlbox.learned.checkpoint import save_checkpoint
from ctrlbox.learned.models import make_model
from ctrlbox.learned.train import evaluate_checkpoint


@pytest.fixture
def dlstm(tmp_path):
    """A small DLSTM whose weights are large enough that its history moves its actions."""
    torch.manual_seed(0)
    model, cfg = make_model("dlstm", hidden=32, n_layer=2, K=5)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(2.0)
    meta = {
        "task": "stabilize",
        "state_mean": [0.0, -1.0, 0.0, 0.0, 0.0, 0.0],
        "state_std": [0.5, 0.2, 0.5, 0.2, 2.0, 3.0],
        "target_return": 5.9,
    }
    save_checkpoint(tmp_path / "dlstm", model.eval(), cfg, meta)
    return tmp_path / "dlstm"


def test_window_and_streaming_are_run_on_the_same_episodes_and_differ(dlstm):
    probe = window_vs_streaming(dlstm, "stabilize", episodes=3)
    window, streaming = probe["window"], probe["streaming"]
    # the window mode is the controller's default: the same returns as a plain evaluation
    plain = evaluate_checkpoint(dlstm, "stabilize", 3, seed=PROBE_SEED)
    np.testing.assert_allclose(window["returns"], plain, atol=1e-6)
    # streaming reached the controller: past the first K steps the carried state changes actions
    assert not np.allclose(window["returns"], streaming["returns"], atol=1e-5)
    for mode in (window, streaming):
        assert len(mode["returns"]) == 3 and 0.0 <= mode["mean"] <= 6.0
        assert mode["mean"] == pytest.approx(np.mean(mode["returns"]), abs=1e-6)
        assert mode["wall_seconds"] > 0 and mode["cpu_seconds"] > 0
