"""Pure-JAX rewards and terminations of Gymnasium environments, for planning in a learned model.

A model-based agent that acts in a Gymnasium environment learns the dynamics but is usually
given the reward: a planner scores imagined trajectories with ``reward(obs, action, next_obs)``
and ``terminated(next_obs)``. :data:`GYM_REWARDS` holds such functions for Gymnasium ids,
written from the environments' source (gymnasium 1.x, default constructor arguments). Every
function is pure JAX on a single example (jit- and vmap-able) and computes in float32.

An entry is *exact* when the environment's reward is a function of ``(obs, action, next_obs)``;
it then agrees with ``env.step`` up to float32 rounding, and ``tolerance`` bounds the absolute
error of a single transition. It is *not exact* when the environment uses something the
observation lacks (the locomotion tasks pay for the x displacement over the frame, but the
default observation excludes the x position): ``tolerance`` then bounds the mean absolute error
over random transitions, and ``note`` gives the figures measured in the tests.

The velocity estimate of the inexact entries is the average of the x velocity observed before
and after the step, ``(obs[i] + next_obs[i]) / 2``: it is far closer to the displacement over
the frame than the velocity after the step alone (figures in the notes).

Actions: the functions see the action that was passed to ``env.step``. Pendulum clips the
torque before costing it, and so does its reward here; the MuJoCo environments cost the raw
action (MuJoCo clamps it only for the physics), and so do their rewards here. ``GymTask``
clips every action to the bounds before stepping, so in mbrax both agree.

Add an entry with :func:`register_gym_reward`; look one up with :func:`get_gym_reward`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from mbrax.types import Array, RewardFn, TerminationFn


class GymRewardEntry(NamedTuple):
    """A Gymnasium environment's reward and termination as pure JAX functions.

    reward(obs[D], action[A], next_obs[D]) -> float32 [] and terminated(next_obs[D]) -> bool [].
    exact: the reward reproduces ``env.step``'s up to float32 rounding.
    tolerance: for an exact entry, the largest absolute error of one transition; otherwise the
    largest mean absolute error over random transitions (``math.inf`` when unknown).
    note: how the reward is computed and, for inexact entries, the measured errors.
    """

    reward: RewardFn
    terminated: TerminationFn
    exact: bool
    tolerance: float
    note: str


def _f32(x) -> Array:
    return jnp.asarray(x, jnp.float32)


def _never(next_obs) -> Array:
    del next_obs
    return jnp.zeros((), bool)


def _sq(action) -> Array:
    return jnp.sum(_f32(action) ** 2)


def _mean_velocity(obs, next_obs, index: int) -> Array:
    return 0.5 * (_f32(obs)[index] + _f32(next_obs)[index])


# --- Pendulum-v1 ----------------------------------------------------------------------------
# obs [cos th, sin th, thdot]; the cost is paid on the state *before* the step and on the torque
# clipped to [-2, 2]: th_norm^2 + 0.1 thdot^2 + 0.001 u^2, th_norm the angle in [-pi, pi).


def pendulum_v1_reward(obs, action, next_obs) -> Array:
    del next_obs
    obs = _f32(obs)
    th = jnp.arctan2(obs[1], obs[0])  # equals angle_normalize(th) up to the sign at +-pi
    u = jnp.clip(_f32(action)[0], -2.0, 2.0)
    return -(th**2 + 0.1 * obs[2] ** 2 + 0.001 * u**2)


# --- InvertedPendulum-v5 --------------------------------------------------------------------
# obs [cart x, pole angle, cart v, pole angular v]; terminated when the observation is not
# finite or |angle| > 0.2; the reward is 1 on every step that does not terminate, else 0.


def inverted_pendulum_v5_terminated(next_obs) -> Array:
    next_obs = _f32(next_obs)
    return ~jnp.all(jnp.isfinite(next_obs)) | (jnp.abs(next_obs[1]) > 0.2)


def inverted_pendulum_v5_reward(obs, action, next_obs) -> Array:
    del obs, action
    return 1.0 - inverted_pendulum_v5_terminated(next_obs).astype(jnp.float32)


# --- HalfCheetah-v5 -------------------------------------------------------------------------
# obs [qpos[1:] (8), qvel (9)]; reward dx/dt - 0.1 |a|^2 with dx the root x displacement over
# the frame (not observed): estimated from the root x velocity obs[8]. Never terminates.


def half_cheetah_v5_reward(obs, action, next_obs) -> Array:
    return _mean_velocity(obs, next_obs, 8) - 0.1 * _sq(action)


# --- Hopper-v5 ------------------------------------------------------------------------------
# obs [qpos[1:] (5), clip(qvel, -10, 10) (6)]; healthy: z = obs[0] > 0.7, -0.2 < angle = obs[1]
# < 0.2, and qpos[2:], qvel in (-100, 100) (the velocities only as clipped in the observation);
# reward dx/dt + healthy - 1e-3 |a|^2; terminated when not healthy.


def _hopper_v5_healthy(next_obs) -> Array:
    o = _f32(next_obs)
    z, angle = o[0], o[1]
    state_ok = jnp.all((o[1:] > -100.0) & (o[1:] < 100.0))
    return state_ok & (z > 0.7) & (z < jnp.inf) & (angle > -0.2) & (angle < 0.2)


def hopper_v5_terminated(next_obs) -> Array:
    return ~_hopper_v5_healthy(next_obs)


def hopper_v5_reward(obs, action, next_obs) -> Array:
    healthy = _hopper_v5_healthy(next_obs).astype(jnp.float32)
    return _mean_velocity(obs, next_obs, 5) + healthy - 1e-3 * _sq(action)


# --- Walker2d-v5 ----------------------------------------------------------------------------
# obs [qpos[1:] (8), clip(qvel, -10, 10) (9)]; healthy: 0.8 < z = obs[0] < 2, -1 < obs[1] < 1;
# reward dx/dt + healthy - 1e-3 |a|^2; terminated when not healthy.


def _walker2d_v5_healthy(next_obs) -> Array:
    o = _f32(next_obs)
    z, angle = o[0], o[1]
    return (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)


def walker2d_v5_terminated(next_obs) -> Array:
    return ~_walker2d_v5_healthy(next_obs)


def walker2d_v5_reward(obs, action, next_obs) -> Array:
    healthy = _walker2d_v5_healthy(next_obs).astype(jnp.float32)
    return _mean_velocity(obs, next_obs, 8) + healthy - 1e-3 * _sq(action)


# --- Swimmer-v5 -----------------------------------------------------------------------------
# obs [qpos[2:] (3), qvel (5)]; reward dx/dt - 1e-4 |a|^2, x velocity obs[3]. Never terminates.


def swimmer_v5_reward(obs, action, next_obs) -> Array:
    return _mean_velocity(obs, next_obs, 3) - 1e-4 * _sq(action)


# --- Reacher-v5 -----------------------------------------------------------------------------
# obs [cos q (2), sin q (2), target xy (2), qvel[:2] (2), (fingertip - target)[:2]]; reward
# -|fingertip - target| - |a|^2 after the step (both bodies at z = 0.01, so the planar distance
# is the full one). Never terminates.


def reacher_v5_reward(obs, action, next_obs) -> Array:
    del obs
    d2 = jnp.sum(_f32(next_obs)[8:10] ** 2)
    positive = d2 > 0.0
    dist = jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)  # safe gradient at 0
    return -dist - _sq(action)


# --- InvertedDoublePendulum-v5 --------------------------------------------------------------
# obs [cart x, sin q1, sin q2, cos q1, cos q2, clip(qvel, -10, 10) (3), constraint force];
# the tip (two 0.6 m links on the cart at height 0) is at x + 0.6 (sin q1 + sin(q1 + q2)),
# y = 0.6 (cos q1 + cos(q1 + q2)); terminated when y <= 1; reward 10 (if not terminated)
# - 0.01 x^2 - (y - 2)^2 - 1e-3 v1^2 - 5e-3 v2^2 with v1, v2 the hinge velocities (obs[6:8];
# the environment uses them unclipped).


def _double_pendulum_tip(next_obs) -> tuple[Array, Array]:
    o = _f32(next_obs)
    x, s1, s2, c1, c2 = o[0], o[1], o[2], o[3], o[4]
    s12 = s1 * c2 + c1 * s2
    c12 = c1 * c2 - s1 * s2
    return x + 0.6 * (s1 + s12), 0.6 * (c1 + c12)


def inverted_double_pendulum_v5_terminated(next_obs) -> Array:
    _, y = _double_pendulum_tip(next_obs)
    return y <= 1.0


def inverted_double_pendulum_v5_reward(obs, action, next_obs) -> Array:
    del obs, action
    o = _f32(next_obs)
    x, y = _double_pendulum_tip(o)
    alive = 10.0 * (y > 1.0).astype(jnp.float32)
    return alive - 0.01 * x**2 - (y - 2.0) ** 2 - 1e-3 * o[6] ** 2 - 5e-3 * o[7] ** 2


# --- Ant-v5 ---------------------------------------------------------------------------------
# obs [qpos[2:] (13), qvel (14), clip(cfrc_ext[1:], -1, 1) (78)]; healthy: the state finite and
# 0.2 <= z = obs[0] <= 1; reward dx/dt + healthy - 0.5 |a|^2 - 5e-4 |contact forces|^2 (the
# world body's external force, left out of the observation, is zero), x velocity obs[13];
# terminated when not healthy.


def _ant_v5_healthy(next_obs) -> Array:
    o = _f32(next_obs)
    return jnp.all(jnp.isfinite(o[:27])) & (o[0] >= 0.2) & (o[0] <= 1.0)


def ant_v5_terminated(next_obs) -> Array:
    return ~_ant_v5_healthy(next_obs)


def ant_v5_reward(obs, action, next_obs) -> Array:
    o = _f32(next_obs)
    healthy = _ant_v5_healthy(o).astype(jnp.float32)
    contact = 5e-4 * jnp.sum(o[27:] ** 2)
    return _mean_velocity(obs, o, 13) + healthy - 0.5 * _sq(action) - contact


# --- MountainCarContinuous-v0 ----------------------------------------------------------------
# obs [position, velocity] after the step; terminated when position >= 0.45 and velocity >= 0
# (goal_velocity); reward 100 on the step that terminates, minus 0.1 a^2 of the action passed
# to step (not clipped; GymTask clips it to [-1, 1] first).


def mountain_car_continuous_v0_terminated(next_obs) -> Array:
    o = _f32(next_obs)
    return (o[0] >= jnp.float32(0.45)) & (o[1] >= 0.0)


def mountain_car_continuous_v0_reward(obs, action, next_obs) -> Array:
    del obs
    goal = mountain_car_continuous_v0_terminated(next_obs).astype(jnp.float32)
    return 100.0 * goal - 0.1 * _f32(action)[0] ** 2


_CARTPOLE_X, _CARTPOLE_THETA = 2.4, 12 * 2 * math.pi / 360


def cartpole_v1_reward(obs, action, next_obs) -> Array:
    """CartPole-v1 (discrete actions): 1 for every step, the terminating one included."""
    del obs, action, next_obs
    return _f32(1.0)


def cartpole_v1_terminated(next_obs) -> Array:
    """The cart beyond 2.4 from the centre or the pole beyond 12 degrees from upright."""
    return (jnp.abs(next_obs[0]) > _CARTPOLE_X) | (jnp.abs(next_obs[2]) > _CARTPOLE_THETA)


_MEAN_VELOCITY = (
    "x displacement over the frame estimated by (obs[{i}] + next_obs[{i}]) / 2 * dt; measured "
    "on 5 x 1,000 random transitions: mean abs error {mean} (per seed {lo}-{hi}), max abs "
    "error {max} (with next_obs[{i}] alone the mean abs error is {alone})"
)

GYM_REWARDS: dict[str, GymRewardEntry] = {
    "CartPole-v1": GymRewardEntry(
        cartpole_v1_reward,
        cartpole_v1_terminated,
        True,
        1e-4,
        "1 per step; terminated with the cart beyond 2.4 or the pole beyond 12 degrees",
    ),  # fmt: skip
    "Pendulum-v1": GymRewardEntry(
        pendulum_v1_reward,
        _never,
        True,
        1e-4,
        "cost on the observation before the step and the torque clipped to [-2, 2]",
    ),
    "InvertedPendulum-v5": GymRewardEntry(
        inverted_pendulum_v5_reward,
        inverted_pendulum_v5_terminated,
        True,
        1e-4,
        "1 unless terminated (|pole angle| > 0.2 or a non-finite observation)",
    ),
    "HalfCheetah-v5": GymRewardEntry(
        half_cheetah_v5_reward,
        _never,
        False,
        0.25,
        _MEAN_VELOCITY.format(i=8, mean=0.17, lo=0.16, hi=0.17, max=0.94, alone=0.25),
    ),
    "Hopper-v5": GymRewardEntry(
        hopper_v5_reward,
        hopper_v5_terminated,
        False,
        0.005,
        _MEAN_VELOCITY.format(i=5, mean=0.0018, lo=0.0017, hi=0.0021, max=0.06, alone=0.043)
        + "; termination exact unless |qvel| > 100 (clipped to 10 in the observation)",
    ),
    "Walker2d-v5": GymRewardEntry(
        walker2d_v5_reward,
        walker2d_v5_terminated,
        False,
        0.02,
        _MEAN_VELOCITY.format(i=8, mean=0.0092, lo=0.0088, hi=0.0095, max=0.13, alone=0.13),
    ),
    "Swimmer-v5": GymRewardEntry(
        swimmer_v5_reward,
        _never,
        False,
        0.02,
        _MEAN_VELOCITY.format(i=3, mean=0.0075, lo=0.0065, hi=0.0089, max=0.36, alone=0.10),
    ),
    "Reacher-v5": GymRewardEntry(
        reacher_v5_reward,
        _never,
        True,
        1e-4,
        "-|fingertip - target| from next_obs[8:10] minus |a|^2",
    ),
    "InvertedDoublePendulum-v5": GymRewardEntry(
        inverted_double_pendulum_v5_reward,
        inverted_double_pendulum_v5_terminated,
        False,
        0.02,
        "tip from the link angles' sines and cosines; the environment's tip site differs from it "
        "by up to ~1e-4 m and its velocity penalty uses the hinge velocities unclipped (the "
        "observation clips them to 10); measured on 5 x 1,000 random transitions: mean abs error "
        "2e-3 (per seed 1.4e-5-1e-2), max abs error 0.34 apart from a termination flip: "
        "termination agrees except within ~1e-4 m of the threshold (1 transition in 5,000)",
    ),
    "MountainCarContinuous-v0": GymRewardEntry(
        mountain_car_continuous_v0_reward,
        mountain_car_continuous_v0_terminated,
        True,
        1e-4,
        "100 on reaching position >= 0.45 with velocity >= 0 (the termination), minus 0.1 a^2; "
        "the environment compares its float64 state, the observation is float32: the flag can "
        "differ within float32 rounding of 0.45",
    ),
    "Ant-v5": GymRewardEntry(
        ant_v5_reward,
        ant_v5_terminated,
        False,
        0.1,
        _MEAN_VELOCITY.format(i=13, mean=0.056, lo=0.049, hi=0.062, max=0.90, alone=0.17)
        + "; default observation with contact forces (105 entries) only",
    ),
}


def register_gym_reward(
    env_id: str,
    reward: RewardFn,
    terminated: TerminationFn | None = None,
    *,
    exact: bool = False,
    tolerance: float | None = None,
    note: str = "",
) -> GymRewardEntry:
    """Register (or replace) the JAX reward and termination of a Gymnasium id.

    ``reward(obs, action, next_obs) -> []`` and ``terminated(next_obs) -> bool []`` must be
    pure JAX on single examples; ``terminated=None`` means the environment never terminates.
    ``tolerance`` defaults to 1e-4 for an exact entry and ``math.inf`` (unknown) otherwise.
    Returns the registered entry.
    """
    if not callable(reward):
        raise TypeError(f"reward must be callable, got {type(reward).__name__}")
    if terminated is not None and not callable(terminated):
        raise TypeError(f"terminated must be callable or None, got {type(terminated).__name__}")
    if tolerance is None:
        tolerance = 1e-4 if exact else math.inf
    entry = GymRewardEntry(
        reward=reward,
        terminated=_never if terminated is None else terminated,
        exact=bool(exact),
        tolerance=float(tolerance),
        note=note,
    )
    GYM_REWARDS[env_id] = entry
    return entry


def get_gym_reward(env_id: str) -> GymRewardEntry:
    """The registered entry of a Gymnasium id; ValueError when there is none."""
    try:
        return GYM_REWARDS[env_id]
    except KeyError:
        raise ValueError(
            f"no JAX reward registered for Gymnasium id '{env_id}'; "
            f"registered: {', '.join(sorted(GYM_REWARDS))}; "
            "add one with mbrax.tasks.register_gym_reward"
        ) from None


__all__ = ["GYM_REWARDS", "GymRewardEntry", "get_gym_reward", "register_gym_reward"]
