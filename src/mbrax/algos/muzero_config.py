"""The configuration of MuZero (:mod:`mbrax.algos.muzero`).

Defaults are sized for cartpole-swingup-discrete on 2 CPU cores (``benchmarks/muzero_cartpole.py``):
actions held for 4 control steps, a 32-unit latent, 128 x 128 networks, Gumbel MuZero with 32
simulations and Q-values not min-max rescaled (``q_scale`` 0.05), a 5-step unroll on 10-step
returns at discount 0.97 bootstrapped by the networks' value, 50 AdamW steps of 128 samples
after every episode. Measured on that task (seed 0, the first 24k env steps): with mctx's
min-max rescaled Q-values the policy collapsed onto zero force (the action cost is the one
difference a short search sees while the pole hangs; returns stayed at 3.6, the return of
doing nothing), and without the action repeat nothing was learned in 6k env steps either.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from mbrax.algos.muzero_search import SEARCHES

BOOTSTRAPS = ("search", "network")


@dataclass(frozen=True)
class MuZeroConfig:
    """Everything a MuZero run needs besides the task."""

    episodes: int = 250
    """real episodes (cartpole-swingup-discrete: 200 control steps each)"""
    action_repeat: int = 4
    """control steps each action is held for (``tasks.repeat.action_repeat``): the search's
    and the model's steps span that many; env steps count control steps"""
    latent: int = 32
    """size of the latent state (min-max normalised to [0, 1], as MuZero's)"""
    hidden: tuple[int, ...] = (128, 128)
    """hidden layer sizes of the representation, dynamics and prediction networks"""
    search: Literal["gumbel", "puct"] = "gumbel"
    """the tree search: Gumbel MuZero (policy target the improved policy) or PUCT (policy
    target the visit distribution)"""
    simulations: int = 32
    """simulations of one search (a learned-model evaluation each)"""
    q_scale: float | None = 0.05
    """Gumbel only: None, mctx's Q-values min-max rescaled over a node's children (any
    difference, however small, a full one); a number, the Q-values in units of the replay's
    reward std times ``q_scale (50 + visits)`` as logits"""
    max_depth: int | None = None
    """the deepest the tree may grow (None: as deep as the simulations take it)"""
    explore: float = 1.0
    """exploration while collecting: the Gumbel noise's scale, or PUCT's Dirichlet fraction
    (0.25 explore) and visit-count temperature (explore)"""
    discount: float = 0.97
    """gamma of the search and of the value targets, in (0, 1)"""
    unroll: int = 5
    """K: steps the dynamics network is unrolled from each sampled state"""
    td_steps: int = 10
    """n of the n-step value targets"""
    bootstrap: Literal["search", "network"] = "network"
    """what the n-step targets bootstrap from: the root value the search had at that step, or
    the current networks' value of that observation"""
    value_weight: float = 1.0
    """weight of the value loss (the policy and reward losses have weight 1)"""
    lr: float = 1e-3
    """Adam learning rate"""
    weight_decay: float = 1e-4
    """AdamW's decoupled weight decay"""
    max_grad_norm: float = 5.0
    """gradients clipped to this global norm"""
    batch: int = 128
    """sampled states per update"""
    updates: int = 50
    """updates after every episode"""
    warmup_episodes: int = 1
    """episodes collected before the first update"""
    eval_every: int = 0
    """every this many env steps (after the episode that reaches or passes each multiple, and
    after the run's last episode), ``eval_episodes`` episodes of the search without exploration
    noise (``explore`` 0: Gumbel's chosen action without the Gumbel noise, PUCT's most visited
    one without the Dirichlet noise), on keys of their own and not stored: the row's
    ``eval_return`` and ``eval_return_std`` (0: none)"""
    eval_episodes: int = 10
    """episodes of each evaluation (the same start states every time)"""

    def __post_init__(self):
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        for name in ("action_repeat", "latent", "simulations", "unroll", "td_steps", "batch",
                     "eval_episodes"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be positive, got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive and non-empty, got {self.hidden}")
        if self.search not in SEARCHES:
            raise ValueError(f"unknown search '{self.search}'; choose one of: "
                             f"{', '.join(SEARCHES)}")  # fmt: skip
        if self.bootstrap not in BOOTSTRAPS:
            raise ValueError(f"unknown bootstrap '{self.bootstrap}'; choose one of: "
                             f"{', '.join(BOOTSTRAPS)}")  # fmt: skip
        if self.q_scale is not None and not self.q_scale > 0:
            raise ValueError(f"q scale must be positive, got {self.q_scale}")
        if self.max_depth is not None and self.max_depth <= 0:
            raise ValueError(f"max depth must be positive, got {self.max_depth}")
        if not self.explore >= 0:
            raise ValueError(f"explore must be >= 0, got {self.explore}")
        if not 0.0 < self.discount < 1.0:
            raise ValueError(f"discount must be in (0, 1), got {self.discount}")
        for name in ("value_weight", "weight_decay"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name.replace('_', ' ')} must be >= 0, got "
                                 f"{getattr(self, name)}")  # fmt: skip
        for name in ("lr", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name.replace('_', ' ')} must be positive, got "
                                 f"{getattr(self, name)}")  # fmt: skip
        if self.updates < 0 or self.warmup_episodes < 0:
            raise ValueError(f"updates and warmup episodes must be >= 0, got {self.updates} "
                             f"and {self.warmup_episodes}")  # fmt: skip
        if self.eval_every < 0:
            raise ValueError(f"eval every must be >= 0 (0: no evaluation), got {self.eval_every}")


__all__ = ["BOOTSTRAPS", "MuZeroConfig"]
