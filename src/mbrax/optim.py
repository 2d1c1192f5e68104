"""A jit-able minimiser shared by the GP hyperparameter fit and PILCO's policy search.

:func:`minimise` runs optax's L-BFGS (with a given line search) or Adam inside one
``lax.while_loop``, keeps the best finite iterate (a step into a region where the objective is
NaN, e.g. a failing Cholesky factorisation, does not lose the progress made) and stops early
once ``patience`` steps in a row gained less than ``tol``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp
import optax

from mbrax.types import Array


def _all_finite(tree) -> Array:
    return jax.tree.reduce(lambda a, x: a & jnp.all(jnp.isfinite(x)), tree, jnp.bool_(True))


def minimise(
    loss: Callable,
    params,
    *,
    iterations: int,
    method: Literal["lbfgs", "adam"] = "lbfgs",
    lr: float = 0.01,
    linesearch=None,
    patience: int,
    tol: float,
    relative: bool = False,
    on_nonfinite: Literal["restart", "stop"] = "restart",
):
    """Minimise ``loss(params)`` (a scalar) for at most ``iterations`` steps.

    Args:
      method: ``"lbfgs"`` (``optax.lbfgs`` with ``linesearch``, its own default if None) or
        ``"adam"`` (``optax.adam(lr)``).
      patience, tol: stop once ``patience`` steps in a row gained less than ``tol`` on the best
        value so far (``tol * (1 + |best|)`` with ``relative``); the first finite step gains.
      on_nonfinite: what a non-finite iterate does: ``"restart"`` the optimiser's next step from
        the best iterate, or ``"stop"``.

    Returns ``(best, values [iterations])``: the iterate with the lowest finite loss (the last
    one included) and the loss at each step taken (NaN for the steps not taken).
    """
    if method == "adam":
        opt = optax.adam(lr)
        vg = jax.value_and_grad(loss)

        def update(x, st):
            val, g = vg(x)
            upd, st = opt.update(g, st, x)
            return optax.apply_updates(x, upd), st, val

    else:
        opt = optax.lbfgs(linesearch=linesearch) if linesearch is not None else optax.lbfgs()
        vg = optax.value_and_grad_from_state(loss)

        def update(x, st):
            val, g = vg(x, state=st)
            upd, st = opt.update(g, st, x, value=val, grad=g, value_fn=loss)
            return optax.apply_updates(x, upd), st, val

    def cond(carry):
        return (carry[4] < iterations) & (carry[5] < patience)

    def body(carry):
        x, st, best, best_val, i, stall, vals = carry
        x2, st, val = update(x, st)
        ok = jnp.isfinite(val) & (val < best_val)
        margin = tol * (1.0 + jnp.abs(best_val)) if relative else tol
        margin = jnp.where(jnp.isfinite(best_val), margin, 0.0)  # the first finite step gains
        gained = ok & (val < best_val - margin)
        best = jax.tree.map(lambda b, y: jnp.where(ok, y, b), best, x)
        best_val = jnp.where(ok, val, best_val)
        finite = _all_finite(x2)
        if on_nonfinite == "restart":
            x2 = jax.tree.map(lambda b, y: jnp.where(finite, y, b), best, x2)
            stall = jnp.where(gained, 0, stall + 1)
        else:
            stall = jnp.where(finite, jnp.where(gained, 0, stall + 1), patience)
        return x2, st, best, best_val, i + 1, stall, vals.at[i].set(val)

    dtype = jax.tree.leaves(params)[0].dtype
    inf = jnp.asarray(jnp.inf, dtype)
    init = (params, opt.init(params), params, inf, 0, 0, jnp.full(iterations, jnp.nan, dtype))
    x, _, best, best_val, _, _, vals = jax.lax.while_loop(cond, body, init)
    last = loss(x)
    better = jnp.isfinite(last) & (last < best_val)
    return jax.tree.map(lambda b, y: jnp.where(better, y, b), best, x), vals


__all__ = ["minimise"]
