"""Tasks: pure-JAX control problems and the Gymnasium bridge."""

from __future__ import annotations

from mbrax.tasks.base import Task, TaskState, make_task, rk4
from mbrax.tasks.car import car_obstacles
from mbrax.tasks.cartpole import cartpole_swingup
from mbrax.tasks.cartpole_track import cartpole_track, cartpole_track_terminal
from mbrax.tasks.disturbances import Disturbance, disturbed, parse_disturbance
from mbrax.tasks.pendulum import pendulum_swingup
from mbrax.tasks.rally import rally_task
from mbrax.tasks.registry import BUILTIN_TASKS, OBS_MODES
from mbrax.tasks.registry import make as _make
from mbrax.tasks.wall import wall_task


def make(name: str, *, obs: str = "state", disturbance=None, **options) -> Task:
    """:func:`mbrax.tasks.registry.make`, then ``disturbance`` added (``disturbed``): a
    :class:`Disturbance`, its text form (``parse_disturbance``) or a sequence of either."""
    task = _make(name, obs=obs, **options)
    if disturbance is None:
        return task
    ds = [disturbance] if isinstance(disturbance, str | Disturbance) else list(disturbance)
    return disturbed(task, *(parse_disturbance(d) if isinstance(d, str) else d for d in ds))


__all__ = [
    "BUILTIN_TASKS",
    "Disturbance",
    "OBS_MODES",
    "Task",
    "TaskState",
    "car_obstacles",
    "cartpole_swingup",
    "cartpole_track",
    "cartpole_track_terminal",
    "disturbed",
    "make",
    "make_task",
    "parse_disturbance",
    "pendulum_swingup",
    "rally_task",
    "rk4",
    "wall_task",
]

from mbrax.tasks.gym_bridge import (  # noqa: E402
    GymTask,
    JaxTaskEnv,
    make_gym_task,
    register_jax_tasks_with_gymnasium,
)
from mbrax.tasks.gym_rewards import (  # noqa: E402
    GYM_REWARDS,
    GymRewardEntry,
    get_gym_reward,
    register_gym_reward,
)

__all__ += [
    "GYM_REWARDS",
    "GymRewardEntry",
    "GymTask",
    "JaxTaskEnv",
    "get_gym_reward",
    "make_gym_task",
    "register_gym_reward",
    "register_jax_tasks_with_gymnasium",
]
