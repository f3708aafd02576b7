"""The pieces the models share: the policy interface, the (R̂, s, a) tokens and the action head.

Written once, as in the original Decision Transformer (kzl/decision-transformer) and the
released Decision LSTM (max7born/decision-lstm): each modality has its own linear embedding to
the hidden size, an optional learned timestep embedding is added to all three tokens of a step,
the tokens are interleaved as (R̂_1, s_1, a_1, R̂_2, s_2, a_2, ...) and layer-normalized. The
action is read from the output at the STATE token (the state token sees R̂_t and s_t but not
a_t), through ``Linear -> tanh -> × action_scale``.

Padding convention (all models): left padding, ``attention_mask`` is 1 (True) for real steps and
0 for padding, as in the original DT. State normalization is not done here: the caller feeds
states already normalized with the dataset's mean and std (stored in the checkpoint).
"""

from __future__ import annotations

import torch
import torch.nn as nn

TIMESTEP_INITS = ("default", "none")  # or a float std


def parse_timestep_init(value: str | float) -> str | float:
    """Normalize a timestep-embedding init option.

    Parameters
    ----------
    value : str or float
        ``"default"`` (PyTorch's N(0, 1) for ``nn.Embedding``, what the original DT does),
        ``"none"`` (no timestep embedding at all), or a positive std such as ``0.02``
        (also accepted as a string, e.g. from the command line).

    Returns
    -------
    str or float
        ``"default"``, ``"none"`` or a positive float.
    """
    if isinstance(value, str) and value in TIMESTEP_INITS:
        return value
    try:
        std = float(value)
    except (TypeError, ValueError):
        raise ValueError(
            f"timestep_init must be 'default', 'none' or a positive std, got {value!r}"
        ) from None
    if not std > 0:
        raise ValueError(f"timestep_init std must be positive, got {std}")
    return std


def real_steps(attention_mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """The attention mask as bool (B, K); all True where no mask is given."""
    if attention_mask is None:
        return torch.ones(like.shape[:2], dtype=torch.bool, device=like.device)
    return attention_mask != 0


class TokenEmbedding(nn.Module):
    """Embed (R̂, s, a) per step and interleave them into one token sequence.

    Parameters
    ----------
    state_dim, act_dim : int
        Sizes of the (normalized) observation and of the action.
    hidden : int
        Embedding size H.
    max_ep_len : int
        Timesteps 0 .. max_ep_len-1 have an embedding (the whole episode: 1500 steps here).
    timestep_init : str or float
        See :func:`parse_timestep_init`.

    Notes
    -----
    The linear embeddings keep PyTorch's default initialization, as in the original code (only
    the GPT-2 body gets GPT-2's N(0, 0.02)); the timestep embedding's "default" is PyTorch's
    N(0, 1), an order of magnitude larger than the other input embeddings (docs/architecture.md).
    """

    def __init__(
        self,
        state_dim: int,
        act_dim: int,
        hidden: int,
        max_ep_len: int,
        timestep_init: str | float = "default",
    ) -> None:
        super().__init__()
        self.hidden = hidden
        self.max_ep_len = max_ep_len
        self.embed_return = nn.Linear(1, hidden)
        self.embed_state = nn.Linear(state_dim, hidden)
        self.embed_action = nn.Linear(act_dim, hidden)
        timestep_init = parse_timestep_init(timestep_init)
        self.embed_timestep = None
        if timestep_init != "none":
            self.embed_timestep = nn.Embedding(max_ep_len, hidden)  # default init N(0, 1)
            if isinstance(timestep_init, float):
                nn.init.normal_(self.embed_timestep.weight, mean=0.0, std=timestep_init)
        self.embed_ln = nn.LayerNorm(hidden)

    def forward(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.Tensor,
    ) -> torch.Tensor:
        """Tokens (B, 3K, H) in the order R̂_1, s_1, a_1, R̂_2, ..."""
        B, K, _ = states.shape
        r = self.embed_return(returns_to_go)  # (B, K, H)
        s = self.embed_state(states)  # (B, K, H)
        a = self.embed_action(actions)  # (B, K, H)
        if self.embed_timestep is not None:
            # A data-dependent check cannot be traced (ONNX export): check in eager mode only.
            if not torch.compiler.is_compiling():
                self._check_timesteps(timesteps)
            t = self.embed_timestep(timesteps)  # (B, K, H)
            r, s, a = r + t, s + t, a + t
        x = torch.stack((r, s, a), dim=2).reshape(B, 3 * K, self.hidden)  # (B, 3K, H)
        return self.embed_ln(x)

    def _check_timesteps(self, timesteps: torch.Tensor) -> None:
        if timesteps.numel() == 0:
            return
        lo, hi = int(timesteps.min()), int(timesteps.max())
        if lo < 0 or hi >= self.max_ep_len:
            raise ValueError(
                f"timesteps must lie in [0, {self.max_ep_len - 1}] (the timestep embedding "
                f"covers max_ep_len={self.max_ep_len} steps), got [{lo}, {hi}]"
            )


Tensor = torch.Tensor


class WindowPolicy(nn.Module):
    """The interface of DT, DLSTM and BC: actions from a window of K steps.

    Arguments of :meth:`forward` and :meth:`act`: ``states`` (B, K, S) float, normalized;
    ``actions`` (B, K, A); ``returns_to_go`` (B, K, 1); ``timesteps`` (B, K) long, in
    [0, max_ep_len); ``attention_mask`` (B, K) bool or float, 1 for real steps (left padding), or
    None. A model ignores what it does not read (BC reads the states only). Subclasses implement
    :meth:`predict`.
    """

    def forward(
        self, states: Tensor, actions: Tensor | None = None, returns_to_go: Tensor | None = None,
        timesteps: Tensor | None = None, attention_mask: Tensor | None = None,
    ) -> Tensor:  # fmt: skip
        """Predicted actions (B, K, A), one for every step of the window."""
        return self.predict(states, actions, returns_to_go, timesteps, attention_mask, False)

    def act(
        self, states: Tensor, actions: Tensor | None = None, returns_to_go: Tensor | None = None,
        timesteps: Tensor | None = None, attention_mask: Tensor | None = None,
    ) -> Tensor:  # fmt: skip
        """The action (B, A) for the last step of the window."""
        return self.predict(states, actions, returns_to_go, timesteps, attention_mask, True)[:, -1]

    def predict(
        self, states: Tensor, actions: Tensor | None, returns_to_go: Tensor | None,
        timesteps: Tensor | None, attention_mask: Tensor | None, last_only: bool,
    ) -> Tensor:  # fmt: skip
        """(B, K, A) predicted actions; with ``last_only`` at least the last one, e.g. (B, 1, A)."""
        raise NotImplementedError


class ActionHead(nn.Module):
    """``Linear -> tanh -> × action_scale``: actions bounded by ±action_scale (V here)."""

    def __init__(self, hidden: int, act_dim: int, action_scale: float) -> None:
        super().__init__()
        self.linear = nn.Linear(hidden, act_dim)
        self.action_scale = float(action_scale)  # a constant of the config, not a weight

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., H) -> (..., A) in [-action_scale, action_scale]."""
        return torch.tanh(self.linear(x)) * self.action_scale

    def extra_repr(self) -> str:
        return f"action_scale={self.action_scale}"
