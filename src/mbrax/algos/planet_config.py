"""PlaNet's configuration: the world model's sizes and loss weights, the latent planner, the
data collection and the updates.

The defaults are a CPU's: a smaller model and planner than the paper's, sized so that an
episode of cart-pole swing-up (200 control steps, action repeat 2) plans and trains in tens of
seconds on 2 cores. Hafner et al. (2019) use deter 200, stoch 30, hidden 200, CNN depth 32,
CEM with horizon 12, 1000 candidates, 100 elites and 10 iterations, 5 seed episodes, 100
updates of 50 chunks of 50 steps after every episode (of 1000 control steps), Adam at 1e-3
(eps 1e-4) clipped at a gradient norm of 1000, free nats 3, exploration noise 0.3 and action
repeat 8 on cart-pole: ``PAPER`` holds them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mbrax.models.latent.rssm import Latent
from mbrax.planners.config import PlannerConfig


def _cem() -> PlannerConfig:
    return PlannerConfig(name="cem", horizon=12, population=300, iterations=5, elites=30,
                         momentum=0.0, execute="mean")  # fmt: skip


@dataclass(frozen=True)
class PlaNetConfig:
    """A PlaNet run (see the module docstring for the paper's values)."""

    latent: Latent = "gaussian"
    """the stochastic latent: gaussian (PlaNet's) or categorical (straight-through, DreamerV2)"""
    deter: int = 128
    """size of the GRU's deterministic state h"""
    stoch: int = 16
    """stochastic latent dimensions (categorical: variables)"""
    classes: int = 16
    """classes per categorical variable"""
    hidden: int = 128
    """width of the transition's, posterior's, heads' and vector encoder's layers"""
    depth: int = 16
    """channels of the convolutional encoder's first stage (frames only)"""
    min_std: float = 0.1
    """the Gaussian latent's smallest std"""
    free_nats: float = 3.0
    """nats per step below which the KL is not pushed down"""
    kl_balance: float = 0.5
    """share of the KL's gradient that trains the prior (0.5: the plain KL, PlaNet's)"""
    kl_scale: float = 1.0
    """weight of the KL term in the loss"""
    planner: PlannerConfig = field(default_factory=_cem)
    """the planner in latent space (CEM, as PlaNet; any sampling planner works)"""
    propagation: Literal["mean", "tsinf"] = "mean"
    """mean: candidates ranked along the prior's mean; tsinf: along one sampled latent path"""
    episodes: int = 60
    """episodes in all, the seed episodes included"""
    seed_episodes: int = 5
    """episodes of uniformly random actions first"""
    train_steps: int = 50
    """world-model updates after every episode"""
    batch: int = 32
    """chunks per update"""
    length: int = 32
    """steps per chunk (repeated steps: the model's)"""
    lr: float = 1e-3
    """Adam's learning rate"""
    grad_clip: float = 1000.0
    """the gradient's global norm is clipped at this"""
    action_noise: float = 0.3
    """std of the Gaussian noise added to the planned action while collecting"""
    action_repeat: int = 2
    """control steps each planned action is held for (the model's step spans them; 2 on
    cart-pole at dt 0.05: 0.1 s a step, as PlaNet's 8 x 0.01 s on DeepMind Control's)"""
    eval_every: int = 0
    """every this many episodes, one more without exploration noise, reported apart and not
    stored (0: none)"""

    def __post_init__(self):
        for name in ("deter", "stoch", "classes", "hidden", "depth", "episodes",
                     "train_steps", "batch", "length", "action_repeat"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 1 <= self.seed_episodes < self.episodes:
            raise ValueError(f"seed_episodes must be in [1, episodes), got "
                             f"{self.seed_episodes} of {self.episodes}")  # fmt: skip
        if self.propagation not in ("mean", "tsinf"):
            raise ValueError(f"unknown propagation '{self.propagation}'; choose mean or tsinf")
        if self.latent not in ("gaussian", "categorical"):
            raise ValueError(f"unknown latent '{self.latent}'; choose gaussian or categorical")
        if not self.lr > 0 or not self.grad_clip > 0 or not self.action_noise >= 0:
            raise ValueError("lr and grad_clip must be positive and action_noise >= 0")
        if not 0.0 <= self.kl_balance <= 1.0:
            raise ValueError(f"kl_balance must be in [0, 1], got {self.kl_balance}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0, got {self.eval_every}")


PAPER = PlaNetConfig(
    deter=200, stoch=30, hidden=200, depth=32,
    planner=PlannerConfig(name="cem", horizon=12, population=1000, iterations=10, elites=100,
                          momentum=0.0, execute="mean"),
    train_steps=100, batch=50, length=50, action_repeat=8,
)  # fmt: skip


__all__ = ["PAPER", "PlaNetConfig"]
