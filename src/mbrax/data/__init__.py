"""Replay data and normalisers."""

from mbrax.data.buffer import (
    ReplayBuffer,
    buffer_add,
    buffer_init,
    load_buffer,
    sample_sequences,
    sample_transitions,
    save_buffer,
    sequence_starts,
    valid_mask,
)
from mbrax.data.normalizer import (
    Normalizer,
    denormalize,
    fit_normalizer,
    identity_normalizer,
    normalize,
)

__all__ = [
    "Normalizer",
    "ReplayBuffer",
    "buffer_add",
    "buffer_init",
    "denormalize",
    "fit_normalizer",
    "identity_normalizer",
    "load_buffer",
    "normalize",
    "sample_sequences",
    "sample_transitions",
    "save_buffer",
    "sequence_starts",
    "valid_mask",
]
