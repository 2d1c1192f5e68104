"""A small box-constrained QP by projected Newton (Bertsekas 1982), for iLQR's control limits.

``min 1/2 x'Hx + g'x`` subject to ``lower <= x <= upper`` with ``H`` positive definite, as in
control-limited DDP (Tassa, Mansard & Todorov 2014): a Newton step on the free set, an Armijo
search along the projection arc, a fixed number of iterations (``lax.scan``).

This is the package's one box-only QP solver. The safety filter's QP
(:func:`mbrax.safety.qp.solve_qp`) is another problem class: general inequality constraints
with slack besides the box, solved by an interior point method (qpax) in float64 and an exact
active-set crossover, with no projected-Newton iteration of its own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

_QP_STEPS = 0.5 ** np.arange(8)  # step sizes tried along the projection arc


def box_qp(h, g, lower, upper, x0, iterations: int):
    """``min ½ x'Hx + g'x`` s.t. ``lower <= x <= upper`` (H positive definite), projected Newton.

    Shapes: ``h[n, n]``, ``g, lower, upper, x0[n]`` (``x0`` the start, clipped into the box;
    bounds may be infinite); ``iterations`` is static (0: return the clipped start). Runs in the
    inputs' dtype; jit- and vmap-able.

    Returns ``(x, free, chol)``: the solution, the mask of controls not clamped at a bound, and
    the Cholesky factor of ``H`` restricted to the free set (identity on the clamped rows).
    """
    n = g.shape[0]
    eye = jnp.eye(n, dtype=h.dtype)
    steps = jnp.asarray(_QP_STEPS, h.dtype)
    f = lambda x: 0.5 * x @ h @ x + g @ x

    def free_set(x):
        grad = g + h @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        hf = jnp.where(free[:, None] & free[None, :], h, eye)
        return grad, free, jnp.linalg.cholesky(hf)

    def newton(x, _):
        grad, free, chol = free_set(x)
        d = -jax.scipy.linalg.cho_solve((chol, True), jnp.where(free, grad, 0.0))
        d = jnp.where(free, d, 0.0)
        cand = jnp.clip(x + steps[:, None] * d, lower, upper)  # [L, n] points on the arc
        ok = jax.vmap(f)(cand) <= f(x) + 0.1 * (cand - x) @ grad
        return jnp.where(jnp.any(ok), cand[jnp.argmax(ok)], x), None

    x = jnp.clip(x0, lower, upper)
    if iterations > 0:
        x, _ = lax.scan(newton, x, None, length=iterations)
    _, free, chol = free_set(x)
    return x, free, chol


__all__ = ["box_qp"]
