"""Decision LSTM: the same (R̂, s, a) tokens through an LSTM that recurs over time.

As in the paper (Siebenborn et al., 2022): DT's transformer replaced by a multi-layer LSTM
(``nn.LSTM(hidden, hidden, n_layer, dropout)``) started from zero state, no positional or
timestep embedding by default (DT's timestep embedding and its init options are available through
``timestep_init``), the action read from the state token through ``tanh × max_action``.

Left padding: an LSTM has no attention mask, so each sequence is rotated until its first real
token comes first, run from zero state, and rotated back. The LSTM then starts from zero state at
the first real step, and padding (which now comes after the real tokens) never reaches a real
output. This requires the mask to be left padding (zeros, then ones), the convention of all models.

``compat="release"`` reproduces defect (1) of the released code: the LSTM is built with
``batch_first=False`` but fed (B, 3K, H), so it reads the batch as time and the 3K tokens as the
batch. It recurs across the minibatch: sample i's output at step t depends on the state token of
step t in samples 0..i, and on nothing else -- no return-to-go, no action, no history (per-step
behaviour cloning that leaks across samples). As released, it also ignores the attention mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ctrlbox.learned.models.tokens import (
    ActionHead,
    TokenEmbedding,
    WindowPolicy,
    check_compat,
    parse_timestep_init,
    real_steps,
)


@dataclass
class DLSTMConfig:
    """Decision LSTM hyperparameters; defaults are the paper's table."""

    state_dim: int = 6  # [cos θ, sin θ, cos α, sin α, θ̇, α̇]
    act_dim: int = 1  # motor voltage
    K: int = 20  # context length in steps (3K tokens)
    n_layer: int = 3
    hidden: int = 128
    dropout: float = 0.1  # between LSTM layers (nn.LSTM's dropout)
    max_ep_len: int = 1500  # size of the optional timestep embedding
    timestep_init: str | float = "none"  # the paper's DLSTM has none; DT's options allowed
    max_action: float = 5.0  # V; the head is tanh × max_action
    compat: str = "paper"  # "release": recurrence across the batch, defect (1)

    def __post_init__(self) -> None:
        check_compat(self.compat)
        self.timestep_init = parse_timestep_init(self.timestep_init)

    @property
    def action_scale(self) -> float:
        """The scale the head applies (the released DLSTM did apply max_action)."""
        return float(self.max_action)


class DecisionLSTM(WindowPolicy):
    """LSTM over (R̂, s, a) tokens; the action at step t is read from the token s_t."""

    def __init__(self, config: DLSTMConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.tokens = TokenEmbedding(
            c.state_dim, c.act_dim, c.hidden, c.max_ep_len, c.timestep_init
        )
        dropout = c.dropout if c.n_layer > 1 else 0.0  # nn.LSTM drops between layers only
        # The released code's defect: batch_first=False, yet fed (B, 3K, H).
        batch_first = c.compat != "release"
        self.lstm = nn.LSTM(c.hidden, c.hidden, c.n_layer, batch_first=batch_first, dropout=dropout)
        self.head = ActionHead(c.hidden, c.act_dim, c.action_scale)

    def predict(self, states, actions, returns_to_go, timesteps, attention_mask, last_only):
        """See :class:`WindowPolicy`; ``last_only`` leaves out the last action token."""
        x = self.tokens(states, actions, returns_to_go, timesteps)  # (B, T, H), T = 3K
        if last_only:  # nothing reads the last action token a_K
            x = x[:, :-1]
        if self.config.compat == "release":
            y, _ = self.lstm(x)  # recurs over B, zero state per token position (defect 1)
            return self.head(y[:, 1::3])  # (B, K, A)
        B, T, H = x.shape
        n_pad = 3 * (states.shape[1] - real_steps(attention_mask, states).sum(dim=1))  # (B,)
        pos = torch.arange(T, device=x.device)  # (T,)
        first_real_first = ((pos[None, :] + n_pad[:, None]) % T)[..., None].expand(B, T, H)
        back = ((pos[None, :] - n_pad[:, None]) % T)[..., None].expand(B, T, H)
        y, _ = self.lstm(x.gather(1, first_real_first))  # (B, T, H), zero initial state
        y = y.gather(1, back)  # (B, T, H), real outputs back at their positions
        return self.head(y[:, 1::3])  # state tokens (B, K, H) -> (B, K, A)
