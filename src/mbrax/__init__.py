"""mbrax: model-based reinforcement learning and control in JAX."""

__version__ = "0.1.0"
