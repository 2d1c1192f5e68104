"""A deterministic policy learned by supervised regression onto a teacher's actions: the
student of distilled MPC (DAgger, ``algos.distill``) and the policy of guided policy search
(``algos.gps``).

* :class:`Student`: an MLP ``obs[D] -> u[A]`` behind an input normaliser, acting
  ``a = c + s tanh(u)`` with ``c, s`` the centre and half-width of the task's action box, so
  every action lies inside it. The normaliser's mean and std and the box are leaves (so the
  checkpoints by key path hold them) that the loss never moves: the forward pass reads them
  under ``stop_gradient``, and :func:`with_normalizer` sets the normaliser from the data.
* The imitation loss: the weighted mean over the data of the squared error in box units,
  ``sum_i ((a_i - a*_i) / s_i)^2`` (a weight per example: a mask, or GPS's weights).
* :func:`fit_student`: ``steps`` Adam steps on minibatches drawn from the valid rows, one
  ``lax.scan``; jit it on the data padded to :func:`size_bucket` rows, so it compiles once per
  bucket and its numbers depend on the data only, not on the capacity of the buffer.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.data.normalizer import fit_normalizer
from mbrax.models.nn import MLP, mlp
from mbrax.types import Array, PRNGKey, TaskSpec


class Student(eqx.Module):
    """``obs[D] -> action[A]``: ``c + s tanh(net((obs - mean) / std))`` (see the module)."""

    net: MLP
    obs_mean: Array  # [D]
    obs_std: Array  # [D]
    centre: Array  # [A]
    scale: Array  # [A]

    def __call__(self, obs: Array) -> Array:
        sg = jax.lax.stop_gradient
        z = (obs - sg(self.obs_mean)) / sg(self.obs_std)
        return sg(self.centre) + sg(self.scale) * jnp.tanh(self.net(z))


def student_init(key: PRNGKey, spec: TaskSpec, hidden=(64, 64), activation: str = "tanh"):
    """A fresh student for the task ``spec`` (identity normaliser)."""
    low = jnp.asarray(spec.act_low, jnp.float32)
    high = jnp.asarray(spec.act_high, jnp.float32)
    net = mlp(key, (spec.obs_dim, *hidden, spec.act_dim), activation)
    d = spec.obs_dim
    return Student(net, jnp.zeros((d,), jnp.float32), jnp.ones((d,), jnp.float32),
                   0.5 * (high + low), 0.5 * (high - low))  # fmt: skip


def with_normalizer(student: Student, obs: Array, weights: Array) -> Student:
    """``student`` with its input normaliser fitted to the rows of ``obs[N, D]`` whose weight
    is positive."""
    norm = fit_normalizer(obs, weights > 0)
    return eqx.tree_at(lambda s: (s.obs_mean, s.obs_std), student, (norm.mean, norm.std))


def imitation_loss(student: Student, obs: Array, actions: Array, weights: Array) -> Array:
    """The weighted mean of ``sum_i ((student(obs)_i - actions_i) / s_i)^2`` over ``obs[N, D]``,
    ``actions[N, A]``, ``weights[N]`` (zero where there is no data)."""
    err = (jax.vmap(student)(obs) - actions) / jax.lax.stop_gradient(student.scale)
    w = weights.astype(err.dtype)
    return jnp.sum(w * jnp.sum(err**2, axis=-1)) / jnp.maximum(jnp.sum(w), 1e-12)


def fit_student(student: Student, opt_state, tx: optax.GradientTransformation, obs: Array,
                actions: Array, size: Array, key: PRNGKey, *, steps: int,
                batch_size: int):  # fmt: skip
    """``steps`` Adam steps of the imitation loss on minibatches of ``batch_size`` drawn
    uniformly (with replacement) from the first ``size`` rows of ``obs[N, D]``,
    ``actions[N, A]`` (the rest is padding: the draws depend on ``size`` only, not on ``N``).
    Returns ``(student, opt_state, losses[steps])``, each loss that of its minibatch before
    the step."""
    ones = jnp.ones((batch_size,), jnp.float32)

    def step(carry, k):
        student, opt_state = carry
        idx = jax.random.randint(k, (batch_size,), 0, jnp.maximum(size, 1))
        loss, grads = jax.value_and_grad(imitation_loss)(student, obs[idx], actions[idx], ones)
        updates, opt_state = tx.update(grads, opt_state, student)
        return (optax.apply_updates(student, updates), opt_state), loss

    (student, opt_state), losses = jax.lax.scan(step, (student, opt_state),
                                                jax.random.split(key, steps))  # fmt: skip
    return student, opt_state, losses


def size_bucket(n: int, smallest: int = 256) -> int:
    """The padded length for ``n`` rows: the next power of two, at least ``smallest``. A fit on
    the first ``size_bucket(n)`` rows of a fixed-capacity dataset compiles once per bucket and
    gives the same numbers whatever the capacity."""
    return max(smallest, 1 << max(int(n) - 1, 0).bit_length())


def student_actor(student: Student) -> acting.Actor:
    """The student as an :class:`mbrax.acting.Actor` (no state, no extras)."""
    return acting.actor(lambda s, key, obs, task_state: (student(obs), s, ()))


@functools.partial(jax.jit, static_argnames=("task", "episodes"))
def _evaluate(task, student: Student, key: PRNGKey, episodes: int) -> Array:
    keys = jax.random.split(key, episodes)
    return jax.vmap(lambda k: acting.episode(task, student_actor(student), k))(keys).ret


def evaluate_student(task, student: Student, key: PRNGKey, episodes: int) -> np.ndarray:
    """Returns ``[episodes]`` of the student on the pure-JAX ``task``: episode ``i`` is
    ``acting.episode(task, actor, jax.random.split(key, episodes)[i])``, so another actor run
    with the same key starts from the same states."""
    return np.asarray(_evaluate(task, student, key, int(episodes)), np.float64)


__all__ = [
    "Student",
    "evaluate_student",
    "fit_student",
    "imitation_loss",
    "size_bucket",
    "student_actor",
    "student_init",
    "with_normalizer",
]
