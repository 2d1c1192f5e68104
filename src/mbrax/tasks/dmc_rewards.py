"""Pure-JAX rewards of DeepMind Control Suite tasks, on their flat observations.

:data:`DMC_REWARDS` maps an mbrax DMC id (``dmc:<domain>-<task>``) to a
:class:`~mbrax.tasks.gym_rewards.GymRewardEntry`: ``reward(obs, action, next_obs)`` and
``terminated(next_obs)`` for one control step (action repeat 1), written from the suite's task
definitions (dm_control 1.0.x). The flat observation is the task's observation dict
concatenated in the order the suite builds it (:data:`mbrax.tasks.dmc.DMC_TASKS` lists the
keys and sizes). No task terminates: episodes end at the time limit only.

The suite pays the reward of the state *after* the physics step, with the action just applied
(cart-pole's control term), so every reward here reads ``next_obs`` and ``action``.

An entry is *exact* when the reward is a function of what the flat observation holds; its
``tolerance`` then bounds the absolute error of one transition (float32 rounding; a threshold
reward may flip within that distance of its threshold). Cheetah-run and walker-walk pay for the
torso subtree's centre-of-mass velocity, which the observation lacks: it is estimated by the
root's x velocity (a joint velocity in ``obs``), and ``tolerance`` bounds the mean absolute
error over random transitions (``benchmarks/dmc_rewards.py`` measures it).

:func:`tolerance` is the suite's reward shaping (``dm_control.utils.rewards.tolerance``)
written in JAX from its documented definition: 1 inside ``bounds``, and outside a sigmoid of
the distance to the nearest bound in units of ``margin``, equal to ``value_at_margin`` at one
margin (0 everywhere outside when ``margin == 0``).

:func:`repeated` turns a one-step reward into that of ``k`` repeated steps (the sum of the k
rewards the suite pays), from the two observations at the ends of the repeat only.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from mbrax.tasks.gym_rewards import GymRewardEntry
from mbrax.types import Array, RewardFn

_DEFAULT_VALUE_AT_MARGIN = 0.1
SIGMOIDS = (
    "gaussian",
    "hyperbolic",
    "long_tail",
    "reciprocal",
    "cosine",
    "linear",
    "quadratic",
    "tanh_squared",
)


def _f32(x) -> Array:
    return jnp.asarray(x, jnp.float32)


def _never(next_obs) -> Array:
    del next_obs
    return jnp.zeros((), bool)


def _sigmoid(d: Array, value_at_1: float, kind: str) -> Array:
    """A decreasing shape of ``d >= 0``: 1 at 0, ``value_at_1`` at 1."""
    zero_ok = kind in ("cosine", "linear", "quadratic")
    if not (0.0 <= value_at_1 < 1.0 if zero_ok else 0.0 < value_at_1 < 1.0):
        raise ValueError(f"value_at_margin {value_at_1} out of range for a {kind} sigmoid")
    if kind == "gaussian":
        return jnp.exp(-0.5 * (d * math.sqrt(-2.0 * math.log(value_at_1))) ** 2)
    if kind == "hyperbolic":
        return 1.0 / jnp.cosh(d * math.acosh(1.0 / value_at_1))
    if kind == "long_tail":
        return 1.0 / ((d * math.sqrt(1.0 / value_at_1 - 1.0)) ** 2 + 1.0)
    if kind == "reciprocal":
        return 1.0 / (jnp.abs(d) * (1.0 / value_at_1 - 1.0) + 1.0)
    if kind == "tanh_squared":
        return 1.0 - jnp.tanh(d * math.atanh(math.sqrt(1.0 - value_at_1))) ** 2
    if kind == "cosine":
        s = d * (math.acos(2.0 * value_at_1 - 1.0) / math.pi)
        return jnp.where(jnp.abs(s) < 1.0, 0.5 * (1.0 + jnp.cos(math.pi * s)), 0.0)
    if kind == "linear":
        s = d * (1.0 - value_at_1)
        return jnp.where(jnp.abs(s) < 1.0, 1.0 - s, 0.0)
    if kind == "quadratic":
        s = d * math.sqrt(1.0 - value_at_1)
        return jnp.where(jnp.abs(s) < 1.0, 1.0 - s**2, 0.0)
    raise ValueError(f"unknown sigmoid '{kind}'; choose one of: {', '.join(SIGMOIDS)}")


def tolerance(
    x,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = _DEFAULT_VALUE_AT_MARGIN,
) -> Array:
    """1 where ``lower <= x <= upper``; outside, ``sigmoid(distance / margin)`` (0 if no margin).

    Elementwise on ``x`` (float32). ``bounds`` may be infinite; ``margin >= 0``.
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"tolerance bounds ({lower}, {upper}): lower above upper")
    if margin < 0:
        raise ValueError(f"tolerance margin {margin} is negative")
    x = _f32(x)
    inside = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(inside, 1.0, 0.0).astype(jnp.float32)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    d = jnp.where(inside, 0.0, d)  # keeps infinities out of the sigmoid (and its gradient)
    return jnp.where(inside, 1.0, _sigmoid(d, value_at_margin, sigmoid)).astype(jnp.float32)


def repeated(step_reward: RewardFn, k: int) -> RewardFn:
    """The reward of ``k`` repeated steps from the one-step ``step_reward``.

    The suite pays ``sum_{i=1..k} r(s_i, a)``; only ``s_0 = obs`` and ``s_k = next_obs`` are
    seen, so the intermediate rewards are interpolated linearly between ``r(s_0, a)`` and
    ``r(s_k, a)``: ``(k - 1) / 2 r(s_0, a) + (k + 1) / 2 r(s_k, a)``, exact for ``k = 1``.
    """
    k = int(k)
    if k < 1:
        raise ValueError(f"action repeat must be at least 1, got {k}")
    if k == 1:
        return step_reward

    def reward(obs, action, next_obs) -> Array:
        start = step_reward(obs, action, obs)  # the reward reads its third argument
        end = step_reward(obs, action, next_obs)
        return 0.5 * (k - 1) * start + 0.5 * (k + 1) * end

    return reward


# --- cartpole-swingup: [cart x, pole cos, pole sin | cart v, pole angular v] ---------------
# upright (cos + 1) / 2, times (1 + centred) / 2 (gaussian, margin 2 on x), (4 + small
# control) / 5 (quadratic, margin 1, 0 at the margin) and (1 + small velocity) / 2 (gaussian,
# margin 5 on the angular velocity).


def cartpole_swingup_reward(obs, action, next_obs) -> Array:
    del obs
    o = _f32(next_obs)
    upright = 0.5 * (o[1] + 1.0)
    centred = 0.5 * (1.0 + tolerance(o[0], margin=2.0))
    control = tolerance(_f32(action)[0], margin=1.0, value_at_margin=0.0, sigmoid="quadratic")
    small_control = (4.0 + control) / 5.0
    small_velocity = 0.5 * (1.0 + tolerance(o[4], margin=5.0))
    return upright * small_control * small_velocity * centred


# --- pendulum-swingup: [pole cos, pole sin | angular v] ------------------------------------
# 1 while the pole is within 8 degrees of upright (cos >= cos 8 deg), else 0.

_PENDULUM_COS = math.cos(math.radians(8.0))


def pendulum_swingup_reward(obs, action, next_obs) -> Array:
    del obs, action
    return tolerance(_f32(next_obs)[0], (_PENDULUM_COS, 1.0))


# --- reacher-easy: [2 joint angles | finger-to-target xy | 2 joint velocities] -------------
# 1 while the finger (radius 0.01) touches the target (radius 0.05 in the easy task).

_REACHER_EASY_RADII = 0.05 + 0.01


def reacher_easy_reward(obs, action, next_obs) -> Array:
    del obs, action
    d = _f32(next_obs)[2:4]
    return tolerance(jnp.sqrt(jnp.sum(d**2)), (0.0, _REACHER_EASY_RADII))


# --- cheetah-run: [qpos[1:] (8) | qvel (9)] -------------------------------------------------
# linear in the torso subtree's x velocity up to 10 m/s (0 at or below 0, 1 from 10 on); the
# subtree velocity is not observed: the root x velocity qvel[0] = obs[8] stands for it.


def cheetah_run_reward(obs, action, next_obs) -> Array:
    del obs, action
    speed = _f32(next_obs)[8]
    return tolerance(speed, (10.0, math.inf), margin=10.0, value_at_margin=0.0, sigmoid="linear")


# --- walker-walk: [orientations (7 bodies x (xx, xz)) | torso height | qvel (9)] -----------
# stand = (3 standing + upright) / 4, standing gaussian below a torso height of 1.2 (margin
# 0.6), upright (1 + torso zz) / 2 (the torso turns about y only, so its zz is its xx =
# obs[0]); times (5 move + 1) / 6, move linear below 1 m/s (margin 0.5, 0.5 at the margin) in
# the subtree's x velocity, estimated by the root x velocity qvel[1] = obs[16].


def walker_walk_reward(obs, action, next_obs) -> Array:
    del obs, action
    o = _f32(next_obs)
    standing = tolerance(o[14], (1.2, math.inf), margin=0.6)
    upright = 0.5 * (1.0 + o[0])
    stand = (3.0 * standing + upright) / 4.0
    move = tolerance(o[16], (1.0, math.inf), margin=0.5, value_at_margin=0.5, sigmoid="linear")
    return stand * (5.0 * move + 1.0) / 6.0


# --- finger-spin: [proximal, distal, tip xz (2) | proximal v, distal v, hinge v | touch (2)]
# 1 while the spinner turns at 15 rad/s or faster the negative way (hinge v <= -15), else 0.


def finger_spin_reward(obs, action, next_obs) -> Array:
    del obs, action
    return (_f32(next_obs)[6] <= -15.0).astype(jnp.float32)


_EXACT = "a function of the flat observation and the action: exact up to float32 rounding"
_ROOT_SPEED = (
    "the torso subtree's centre-of-mass x velocity is not observed: the root x velocity "
    "obs[{i}] stands for it (mean abs error over random transitions in BENCHMARKS.md)"
)

DMC_REWARDS: dict[str, GymRewardEntry] = {
    "dmc:cartpole-swingup": GymRewardEntry(cartpole_swingup_reward, _never, True, 1e-4, _EXACT),
    "dmc:pendulum-swingup": GymRewardEntry(pendulum_swingup_reward, _never, True, 1e-4, _EXACT),
    "dmc:reacher-easy": GymRewardEntry(reacher_easy_reward, _never, True, 1e-4, _EXACT),
    "dmc:cheetah-run": GymRewardEntry(
        cheetah_run_reward, _never, False, 0.05, _ROOT_SPEED.format(i=8)
    ),
    "dmc:walker-walk": GymRewardEntry(
        walker_walk_reward, _never, False, 0.05, _ROOT_SPEED.format(i=16)
    ),
    "dmc:finger-spin": GymRewardEntry(finger_spin_reward, _never, True, 1e-4, _EXACT),
}


def get_dmc_reward(task_id: str) -> GymRewardEntry:
    """The registered entry of a DMC id (``dmc:<domain>-<task>``); ValueError when none."""
    try:
        return DMC_REWARDS[task_id]
    except KeyError:
        raise ValueError(
            f"no JAX reward registered for '{task_id}'; registered: "
            f"{', '.join(sorted(DMC_REWARDS))}"
        ) from None


__all__ = ["DMC_REWARDS", "SIGMOIDS", "get_dmc_reward", "repeated", "tolerance"]
