"""A small pure-JAX renderer for the built-in tasks: frames straight from observations.

Each renderer maps one observation to an RGB frame ``uint8[H, W, 3]`` by evaluating, for
every pixel, its distance to the shapes of the scene (a signed-distance rasteriser), so a
whole episode renders in one ``vmap`` with no graphics backend.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbrax.tasks import cartpole, pendulum

BACKGROUND = jnp.array([250, 250, 250], jnp.float32)
TRACK = jnp.array([120, 120, 120], jnp.float32)
CART = jnp.array([40, 70, 160], jnp.float32)
POLE = jnp.array([200, 120, 40], jnp.float32)
TARGET = jnp.array([60, 170, 60], jnp.float32)


def _grid(height, width, x_range, y_range):
    xs = jnp.linspace(x_range[0], x_range[1], width)
    ys = jnp.linspace(y_range[1], y_range[0], height)
    return jnp.meshgrid(xs, ys)  # [H, W] each


def _segment_distance(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = jnp.clip(((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy + 1e-12), 0.0, 1.0)
    return jnp.hypot(px - (ax + t * dx), py - (ay + t * dy))


def _paint(img, mask, color):
    return jnp.where(mask[..., None], color, img)


def render_cartpole(obs, *, height: int = 200, width: int = 400, half_width: float = 3.0):
    """Frame of the cart-pole from obs [p, v, sin th, cos th, omega]; the view follows the
    cart when it leaves [-half_width, half_width]."""
    p, s, c = obs[0], obs[2], obs[3]
    centre = jnp.clip(p, -1e3, 1e3) - jnp.clip(p, -half_width + 0.5, half_width - 0.5)
    aspect = height / width
    x_range = (centre - half_width, centre + half_width)
    y_range = (-half_width * aspect - 0.1 + 0.3, half_width * aspect + 0.3)
    px, py = _grid(height, width, x_range, y_range)
    ln = cartpole.POLE_LENGTH
    img = jnp.broadcast_to(BACKGROUND, (height, width, 3))
    img = _paint(img, jnp.abs(py + 0.12) < 0.012, TRACK)
    img = _paint(img, jnp.hypot(px, py - ln) < 0.05, TARGET)
    img = _paint(img, (jnp.abs(px - p) < 0.2) & (jnp.abs(py) < 0.1), CART)
    tip_x, tip_y = p + ln * s, -ln * c
    img = _paint(img, _segment_distance(px, py, p, 0.0, tip_x, tip_y) < 0.025, POLE)
    return img.astype(jnp.uint8)


def render_pendulum(obs, *, height: int = 240, width: int = 240):
    """Frame of the pendulum from obs [sin th, cos th, omega]."""
    s, c = obs[0], obs[1]
    ln = pendulum.LENGTH
    px, py = _grid(height, width, (-1.3, 1.3), (-1.3, 1.3))
    img = jnp.broadcast_to(BACKGROUND, (height, width, 3))
    img = _paint(img, jnp.hypot(px, py - ln) < 0.06, TARGET)
    img = _paint(img, _segment_distance(px, py, 0.0, 0.0, ln * s, -ln * c) < 0.04, POLE)
    img = _paint(img, jnp.hypot(px, py) < 0.06, CART)
    return img.astype(jnp.uint8)


RENDERERS = {"cartpole-swingup": render_cartpole, "pendulum-swingup": render_pendulum}


def render_episode(task_name: str, obs):
    """Frames ``uint8[T, H, W, 3]`` for observations ``obs[T, D]`` of a built-in task."""
    if task_name not in RENDERERS:
        raise ValueError(f"no built-in renderer for task '{task_name}'")
    return jax.jit(jax.vmap(RENDERERS[task_name]))(obs)
