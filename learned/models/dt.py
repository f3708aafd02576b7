"""Decision Transformer: a GPT-2 causal transformer over (R̂, s, a) tokens.

A faithful, dependency-free rewrite of the original DT (kzl/decision-transformer, which wraps
Hugging Face's GPT-2 with its positional embedding removed): pre-LayerNorm blocks of causal
self-attention and an MLP of width 4H, a final LayerNorm, GPT-2's weight initialization for the
transformer body (N(0, 0.02), residual projections N(0, 0.02/sqrt(2 n_layer))) and PyTorch's
defaults for the input embeddings. Position comes from the learned timestep embedding, which
covers the whole episode (``max_ep_len`` = 1500 steps here, see docs/architecture.md).

The activation of the GPT-2 MLP is ``relu``: that is the original DT's and the released code's
``--activation_function`` default, and the training command of the release does not change it.
The "tanh" of the paper's table is the nonlinearity shared by all three models: the
``tanh × max_action`` action head (and BC's hidden layers, and the LSTM's cell); GPT-2's own
``gelu`` and ``tanh`` are options.

``compat="release"`` reproduces defect (2) of the released code: the action scale was passed as
``scale=`` instead of ``scalar=`` and silently swallowed by ``GPT2Config``, so the head is
``tanh × 1``: actions capped at ±1 V whatever ``max_action`` says.
"""

from __future__ import annotations

import math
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

ACTIVATIONS = {"relu": nn.ReLU, "gelu": lambda: nn.GELU(approximate="tanh"), "tanh": nn.Tanh}


@dataclass
class DTConfig(values.Checked):
    """Decision Transformer hyperparameters; defaults are the paper's table (see module doc)."""

    state_dim: int = values.field(6, 1, 4096)  # [cos θ, sin θ, cos α, sin α, θ̇, α̇]
    act_dim: int = values.field(1, 1, 256)  # motor voltage
    K: int = values.field(20, 1, 100_000)  # context length in steps (3K tokens)
    n_layer: int = values.field(3, 1, 256)
    n_head: int = values.field(1, 1, 256)
    hidden: int = values.field(128, 1, 65536)
    # embedding, attention and residual dropout (GPT-2's three)
    dropout: float = values.field(0.1, 0.0, 1.0, high_open=True)
    # GPT-2 MLP: "relu" (DT's default) | "gelu" | "tanh"
    activation: str = values.field("relu", choices=tuple(ACTIVATIONS))
    # timestep embedding size: the whole 6 s episode at 250 Hz
    max_ep_len: int = values.field(1500, 1, 100_000_000)
    timestep_init: str | float = "default"  # "default" N(0,1) | "none" | std, e.g. 0.02
    max_action: float = values.field(5.0, 0.0, 1e6, low_open=True)  # V; the head is tanh × it
    # "release": action scale ignored (±1), defect (2)
    compat: str = values.field("paper", choices=COMPATS)

    def __post_init__(self) -> None:
        self.timestep_init = parse_timestep_init(self.timestep_init)
        super().__post_init__()
        if self.hidden % self.n_head:
            raise ValueError(f"hidden={self.hidden} is not divisible by n_head={self.n_head}")

    @property
    def action_scale(self) -> float:
        """The scale the head applies: 1.0 under compat="release" (defect 2)."""
        return 1.0 if self.compat == "release" else float(self.max_action)


class CausalSelfAttention(nn.Module):
    def __init__(self, config: DTConfig) -> None:
        super().__init__()
        self.n_head = config.n_head
        self.c_attn = nn.Linear(config.hidden, 3 * config.hidden)  # q, k, v for all heads
        self.c_proj = nn.Linear(config.hidden, config.hidden)
        self.attn_dropout = config.dropout
        self.resid_dropout = nn.Dropout(config.dropout)

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, rows: slice = slice(None)
    ) -> torch.Tensor:
        """x (B, T, H); allowed (B, 1, T, T) bool, True where query may attend key.

        Only the query ``rows`` are computed: (B, Tq, H) out.
        """
        B, T, H = x.shape
        q, k, v = self.c_attn(x).split(H, dim=2)
        q = q[:, rows]
        Tq = q.shape[1]
        q = q.view(B, Tq, self.n_head, H // self.n_head).transpose(1, 2)  # (B, nh, Tq, hs)
        k = k.view(B, T, self.n_head, H // self.n_head).transpose(1, 2)  # (B, nh, T, hs)
        v = v.view(B, T, self.n_head, H // self.n_head).transpose(1, 2)  # (B, nh, T, hs)
        p = self.attn_dropout if self.training else 0.0
        mask = allowed[:, :, rows]  # (B, 1, Tq, T)
        y = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        y = y.transpose(1, 2).contiguous().view(B, Tq, H)  # (B, Tq, H)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, config: DTConfig) -> None:
        super().__init__()
        self.c_fc = nn.Linear(config.hidden, 4 * config.hidden)
        self.act = ACTIVATIONS[config.activation]()
        self.c_proj = nn.Linear(4 * config.hidden, config.hidden)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(self.act(self.c_fc(x))))  # (B, T, H)


class Block(nn.Module):
    def __init__(self, config: DTConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.hidden)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.hidden)
        self.mlp = MLP(config)

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, rows: slice = slice(None)
    ) -> torch.Tensor:
        x = x[:, rows] + self.attn(self.ln_1(x), allowed, rows)  # (B, Tq, H)
        return x + self.mlp(self.ln_2(x))


class DecisionTransformer(WindowPolicy):
    """GPT-2 over (R̂, s, a) tokens; the action at step t is read from the token s_t."""

    def __init__(self, config: DTConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.tokens = TokenEmbedding(
            c.state_dim, c.act_dim, c.hidden, c.max_ep_len, c.timestep_init
        )
        self.drop = nn.Dropout(c.dropout)
        self.blocks = nn.ModuleList([Block(c) for _ in range(c.n_layer)])
        self.ln_f = nn.LayerNorm(c.hidden)
        self.head = ActionHead(c.hidden, c.act_dim, c.action_scale)
        # GPT-2's initialization, for the transformer body only (as GPT2Model's post_init).
        for block in self.blocks:
            block.apply(self._init_gpt2)
        for name, p in self.blocks.named_parameters():
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * c.n_layer))

    @staticmethod
    def _init_gpt2(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def predict(self, states, actions, returns_to_go, timesteps, attention_mask, last_only):
        """See :class:`WindowPolicy`; ``last_only`` computes the last state token only."""
        x = self.drop(self.tokens(states, actions, returns_to_go, timesteps))  # (B, 3K, H)
        real = real_steps(attention_mask, states).repeat_interleave(3, dim=1)  # (B, 3K)
        if last_only:  # nothing attends to the last action token a_K: leave it out
            x, real = x[:, :-1], real[:, :-1]
        T = x.shape[1]
        causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()  # (T, T)
        diag = torch.eye(T, dtype=torch.bool, device=x.device)
        # Padded keys are hidden; every token sees itself, so a padded query's softmax is never
        # empty (no NaN) -- real tokens never see padding either way.
        allowed = (causal & real[:, None, None, :]) | diag  # (B, 1, T, T)
        for block in self.blocks[:-1]:
            x = block(x, allowed)  # (B, T, H)
        # The last block computes only the rows the head reads: the state tokens, or the last.
        rows = slice(T - 1, T) if last_only else slice(1, T, 3)
        x = self.blocks[-1](x, allowed, rows)  # (B, K or 1, H)
        return self.head(self.ln_f(x))  # (B, K or 1, A)
