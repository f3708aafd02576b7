"""Behaviour cloning: an MLP over the K most recent (normalized) states.

The paper's BC is the released code's ``sb-bc`` model (the one behind its released BC
checkpoints): ``Linear(K·S, H)``, then ``n_layer - 1`` times ``Linear(H, H)``, each followed by
tanh, and a ``Linear(H, A) -> tanh -> × max_action`` head; no dropout. ``activation="relu"`` with
``dropout`` gives the original DT repository's ``MLPBCModel`` instead. BC reads no return-to-go,
no actions and no timesteps: they are accepted for the common signature and ignored.

Positions: :meth:`BehaviourCloning.forward` predicts the action at every step t of the window
from the K states ending at t (zero states before the window start, exactly what the model sees
at the start of an episode), so it is trained like DT and DLSTM. At the last step this is the
whole window, which is all :meth:`BehaviourCloning.act` computes (one MLP pass). Padded steps
(``attention_mask`` 0) are zeroed, so the padding value (0 in normalized units, the dataset mean)
is the same in training and deployment whatever the sampler filled in.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

import ctrlbox.values as values
from ctrlbox.learned.choices import COMPATS
from ctrlbox.learned.models.tokens import ActionHead, WindowPolicy

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


@dataclass
class BCConfig(values.Checked):
    """Behaviour-cloning hyperparameters; defaults are the paper's table."""

    state_dim: int = values.field(6, 1, 4096)  # [cos θ, sin θ, cos α, sin α, θ̇, α̇]
    act_dim: int = values.field(1, 1, 256)  # motor voltage
    K: int = values.field(20, 1, 100_000)  # stacked states
    n_layer: int = values.field(3, 1, 256)  # hidden layers
    hidden: int = values.field(256, 1, 65536)
    dropout: float = values.field(0.0, 0.0, 1.0, high_open=True)  # after each hidden activation
    # "tanh" (released sb-bc) | "relu" (DT repo's MLPBCModel)
    activation: str = values.field("tanh", choices=tuple(ACTIVATIONS))
    max_action: float = values.field(5.0, 0.0, 1e6, low_open=True)  # V; the head is tanh × it
    # accepted for a uniform CLI; the released BC has no defect
    compat: str = values.field("paper", choices=COMPATS)

    @property
    def action_scale(self) -> float:
        return float(self.max_action)


class BehaviourCloning(WindowPolicy):
    """MLP over K stacked states -> action."""

    def __init__(self, config: BCConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        layers: list[nn.Module] = []
        width = c.K * c.state_dim
        for _ in range(c.n_layer):
            layers += [nn.Linear(width, c.hidden), ACTIVATIONS[c.activation]()]
            if c.dropout > 0:
                layers.append(nn.Dropout(c.dropout))
            width = c.hidden
        self.mlp = nn.Sequential(*layers)
        self.head = ActionHead(c.hidden, c.act_dim, c.action_scale)

    def _masked(self, states: torch.Tensor, attention_mask: torch.Tensor | None) -> torch.Tensor:
        if attention_mask is None:
            return states
        return states * (attention_mask != 0).to(states.dtype)[..., None]  # (B, L, S)

    def predict(self, states, actions, returns_to_go, timesteps, attention_mask, last_only):
        """Actions (B, L, A), each from the K states ending at its step (zeros before the first);
        ``last_only``: (B, 1, A) from the last K states. Reads only ``states`` and the mask."""
        B, L, S = states.shape
        K = self.config.K
        x = self._masked(states, attention_mask)
        if last_only:
            x = x[:, -K:]  # (B, min(L, K), S)
            if L < K:
                x = torch.cat([x.new_zeros(B, K - L, S), x], dim=1)  # (B, K, S)
            return self.head(self.mlp(x.reshape(B, 1, K * S)))  # (B, 1, A)
        x = torch.cat([x.new_zeros(B, K - 1, S), x], dim=1)  # (B, L+K-1, S)
        windows = x.unfold(1, K, 1)  # (B, L, S, K): window t ends at step t
        windows = windows.transpose(2, 3).reshape(B, L, K * S)  # (B, L, K·S), oldest first
        return self.head(self.mlp(windows))  # (B, L, A)
