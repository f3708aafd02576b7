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

Streaming (:meth:`DecisionLSTM.stream_step`): instead of re-running a window of K steps from zero
state at every control step, the LSTM state (h, c) is carried from step to step and each step
feeds only its new tokens. At step t the tokens are a_{t-1} (the previous action, known now),
R̂_t and s_t; the action is read from the output at s_t. Feeding a_{t-1} at the start of step t
instead of at the end of step t-1 is the same sequence of LSTM inputs (the state carries), and
puts one LSTM call on a control step instead of two. On the first K steps of an episode the window
starts at the episode start, so window and streaming see the same tokens from the same zero state
and give the same action (to float rounding); afterwards the window forgets what lies before its
first step and streaming does not. A model trained on K-step windows has never seen a history
longer than K; ``train_sequence`` trains on longer sequences (the sampler's windows are that many
steps, the LSTM runs over each from zero state), which is what streaming inference needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

import ctrlbox.values as values
from ctrlbox.learned.choices import COMPATS
from ctrlbox.learned.models.tokens import (
    ActionHead,
    TokenEmbedding,
    WindowPolicy,
    parse_timestep_init,
    real_steps,
)


@dataclass
class DLSTMConfig(values.Checked):
    """Decision LSTM hyperparameters; defaults are the paper's table."""

    state_dim: int = values.field(6, 1, 4096)  # [cos θ, sin θ, cos α, sin α, θ̇, α̇]
    act_dim: int = values.field(1, 1, 256)  # motor voltage
    K: int = values.field(20, 1, 100_000)  # context length in steps (3K tokens)
    n_layer: int = values.field(3, 1, 256)
    hidden: int = values.field(128, 1, 65536)
    # between LSTM layers (nn.LSTM's dropout)
    dropout: float = values.field(0.1, 0.0, 1.0, high_open=True)
    max_ep_len: int = values.field(1500, 1, 100_000_000)  # size of the optional timestep embedding
    timestep_init: str | float = "none"  # the paper's DLSTM has none; DT's options allowed
    max_action: float = values.field(5.0, 0.0, 1e6, low_open=True)  # V; the head is tanh × it
    # "release": recurrence across the batch, defect (1)
    compat: str = values.field("paper", choices=COMPATS)
    # Steps per training sequence; 0: K, the paper's windows. Longer sequences (up to whole
    # episodes) train the LSTM on the long histories streaming inference carries (see the module
    # docstring); inference in window mode still uses K.
    train_sequence: int = values.field(0, 0, 100_000_000)

    def __post_init__(self) -> None:
        self.timestep_init = parse_timestep_init(self.timestep_init)
        super().__post_init__()

    @property
    def sequence_length(self) -> int:
        """Steps per training sequence: ``train_sequence``, or K when it is 0."""
        return int(self.train_sequence or self.K)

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
        dtype = self.lstm.weight_ih_l0.dtype  # float32, or bf16 where an adapter cast the LSTM
        # In inference, a batch of full windows (every step of an evaluation after the first K)
        # needs no rotation: the two gathers would copy x and y unchanged (at batch 30 they took
        # 1 ms of a 7 ms bf16 step). Training and export keep the one code path.
        if not self.training and not torch.compiler.is_compiling() and not bool(n_pad.any()):
            y, _ = self.lstm(x.to(dtype))  # (B, T, H), zero initial state
            return self.head(y.to(x.dtype)[:, 1::3])  # (B, K, A)
        pos = torch.arange(T, device=x.device)  # (T,)
        first_real_first = ((pos[None, :] + n_pad[:, None]) % T)[..., None].expand(B, T, H)
        back = ((pos[None, :] - n_pad[:, None]) % T)[..., None].expand(B, T, H)
        y, _ = self.lstm(x.gather(1, first_real_first).to(dtype))  # (B, T, H), zero state
        y = y.to(x.dtype).gather(1, back)  # (B, T, H), real outputs back at their positions
        return self.head(y[:, 1::3])  # state tokens (B, K, H) -> (B, K, A)

    def stream_step(
        self,
        returns_to_go: torch.Tensor,
        states: torch.Tensor,
        timesteps: torch.Tensor,
        prev_actions: torch.Tensor | None = None,
        hc: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """One streaming step (see the module docstring): the action at step t and the new state.

        Parameters
        ----------
        returns_to_go : (B, 1) R̂_t.
        states : (B, S) s_t, normalized.
        timesteps : (B,) long, t, unclipped (read only with a timestep embedding).
        prev_actions : (B, A) a_{t-1}; None at the episode's first step.
        hc : the (h, c) this returned at the previous step, each (n_layer, B, H); None: zeros.

        Returns
        -------
        action : (B, A)
        hc : the LSTM state after s_t (a_t not fed yet: the next step feeds it).
        """
        if self.config.compat == "release":
            raise ValueError(
                "the released DLSTM (compat='release') recurs across the batch, not over time: "
                "it has no state to carry, so it cannot stream"
            )
        emb = self.tokens
        r = emb.embed_return(returns_to_go)  # (B, H)
        s = emb.embed_state(states)  # (B, H)
        parts = [r, s]
        last = self.config.max_ep_len - 1  # the window clips its timesteps there too
        if emb.embed_timestep is not None:
            t = emb.embed_timestep(timesteps.clamp(0, last))  # (B, H)
            parts = [r + t, s + t]
        if prev_actions is not None:
            a = emb.embed_action(prev_actions)  # (B, H)
            if emb.embed_timestep is not None:
                a = a + emb.embed_timestep((timesteps - 1).clamp(0, last))
            parts.insert(0, a)
        x = emb.embed_ln(torch.stack(parts, dim=1))  # (B, 2 or 3, H), as TokenEmbedding's
        # torch runs a CPU LSTM through oneDNN, which prepares its weights on every call: for 3
        # tokens that costs more than the arithmetic (measured at batch 1: 465 µs a step through
        # oneDNN, 255 µs through ATen's own kernels, on the loaded 2-core VM). oneDNN is switched
        # off for this call only (a process-wide flag, put back at once); windows keep it.
        mkldnn = torch.backends.mkldnn.enabled
        torch.backends.mkldnn.enabled = False
        try:
            y, hc = self.lstm(x.to(self.lstm.weight_ih_l0.dtype), hc)  # (B, 2 or 3, H)
            y = y.to(x.dtype)
        finally:
            torch.backends.mkldnn.enabled = mkldnn
        return self.head(y[:, -1]), hc  # from the s_t token: (B, A)
