"""SAC's hyperparameters (:class:`SACConfig`), apart from the learner in
:mod:`mbrax.policies.sac` that re-exports it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class SACConfig:
    """SAC's hyperparameters (defaults: the paper's Table 1 where it has the entry)."""

    hidden: tuple[int, ...] = (256, 256)
    """hidden layer sizes of the actor and of each critic (paper: two layers of 256)"""
    activation: Literal["relu", "silu", "tanh", "elu"] = "relu"
    """activation between hidden layers (paper: ReLU)"""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (paper: 3e-4)"""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics (paper: 3e-4)"""
    alpha_lr: float = 3e-4
    """Adam learning rate of log alpha (paper: 3e-4)"""
    batch_size: int = 256
    """transitions per minibatch (paper: 256)"""
    discount: float = 0.99
    """discount factor in (0, 1] (paper: 0.99)"""
    tau: float = 0.005
    """target smoothing: target <- tau * critic + (1 - tau) * target each update (paper: 0.005)"""
    init_temperature: float = 1.0
    """initial alpha, the entropy bonus's weight (learned from there on)"""
    target_entropy: float | None = None
    """entropy alpha is tuned toward, in nats (None: -act_dim, the paper's choice)"""
    log_std_min: float = -20.0
    """lower clip of the actor's log standard deviation"""
    log_std_max: float = 2.0
    """upper clip of the actor's log standard deviation"""
    buffer_capacity: int = 1_000_000
    """replay buffer capacity in transitions (paper: 1e6)"""
    warmup_steps: int = 10_000
    """transitions (all environments together) of uniformly random actions before the actor
    acts; the updates start once they are in the buffer"""
    updates_per_step: float = 1.0
    """gradient updates per transition collected (paper: 1); updates_per_step * n_envs, a
    whole number, is how many follow every step of the environments"""
    n_envs: int = 1
    """parallel environments, each resetting on its own"""
    chunk_steps: int = 1000
    """steps of every environment per train_chunk call (one compiled program)"""

    def __post_init__(self):
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive and non-empty, got {self.hidden}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_temperature"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.batch_size <= 0:
            raise ValueError(f"batch size must be positive, got {self.batch_size}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(
                f"log_std_min must be below log_std_max, got {self.log_std_min}, {self.log_std_max}"
            )
        if self.n_envs <= 0:
            raise ValueError(f"n_envs must be positive, got {self.n_envs}")
        if self.buffer_capacity < self.n_envs:
            raise ValueError(
                f"buffer capacity ({self.buffer_capacity}) must hold one step of all "
                f"{self.n_envs} environments"
            )
        if self.warmup_steps < 0:
            raise ValueError(f"warmup steps must be non-negative, got {self.warmup_steps}")
        g = self.updates_per_step * self.n_envs
        if g < 1 or abs(g - round(g)) > 1e-9:
            raise ValueError(
                f"updates_per_step * n_envs must be a positive whole number, got {g:g}"
            )
        if self.chunk_steps <= 0:
            raise ValueError(f"chunk steps must be positive, got {self.chunk_steps}")

    @property
    def updates_per_env_step(self) -> int:
        """Gradient updates after every step of the ``n_envs`` environments."""
        return int(round(self.updates_per_step * self.n_envs))


__all__ = ["SACConfig"]
