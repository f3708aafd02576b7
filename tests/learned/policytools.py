"""Small learned policies for the adapter's tests: a checkpoint of untrained weights, scaled up so
that history visibly matters, and the controller built on it (tests/learned/test_streaming.py,
tests/learned/test_controller_paths.py)."""

from __future__ import annotations

import torch

from ctrlbox import FurutaModel
from ctrlbox.controllers.base import ControlContext
from ctrlbox.learned.checkpoint import save_checkpoint
from ctrlbox.learned.models import make_model
from ctrlbox.registry import make_controller

MEAN = [0.1, -0.2, -0.9, 0.05, 0.3, -0.4]
STD = [0.5, 0.7, 0.2, 0.6, 2.0, 3.0]


def save_small(folder, kind, **config):
    """A checkpoint of a ``kind`` policy (32 wide, 2 layers) with the normalization above."""
    torch.manual_seed(0)
    model, cfg = make_model(kind, hidden=32, n_layer=2, **config)
    with torch.no_grad():  # larger weights than the init, so that history visibly matters
        for p in model.parameters():
            p.mul_(2.0)
    meta = {"task": "stabilize", "state_mean": MEAN, "state_std": STD, "target_return": 5.9}
    save_checkpoint(folder, model.eval(), cfg, meta)
    return folder


def controller_on(folder, kind, **options):
    """The ``kind`` controller of the checkpoint in ``folder`` on the stabilize task."""
    ctx = ControlContext(FurutaModel(), 0.004, task="stabilize")
    return make_controller(kind, ctx, checkpoint=str(folder), **options)
