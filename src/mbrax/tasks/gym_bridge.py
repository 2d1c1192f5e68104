"""The bridge between mbrax tasks and Gymnasium, both ways.

:class:`GymTask` (built by :func:`make_gym_task`) lets mbrax's algorithms act in any Gymnasium
environment with a 1-D Box observation space and a 1-D Box or a ``Discrete`` action space: the
environment is stepped in Python and the planner is given the environment's reward as pure JAX
functions, from :data:`mbrax.tasks.gym_rewards.GYM_REWARDS` or passed in. A ``Discrete(n)``
action space is mbrax's discrete action (``TaskSpec.num_actions = n``: the index as a float
``action[1]`` in ``[0, n - 1]``, rounded to an int when the environment is stepped).

:class:`JaxTaskEnv` goes the other way: it wraps a pure-JAX :class:`~mbrax.tasks.base.Task` as a
``gymnasium.Env`` so that other tools can use it, and :func:`register_jax_tasks_with_gymnasium`
makes the built-in tasks available as ``gymnasium.make("mbrax/<name>-v0")``.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import parse_env_id

from mbrax.tasks.base import Task
from mbrax.tasks.gym_rewards import get_gym_reward
from mbrax.types import RewardFn, TaskSpec, TerminationFn

if TYPE_CHECKING:
    from mbrax.tasks.dmc import DMCTask

# keyword arguments of gymnasium.make that leave the reward alone (others go to the constructor)
_MAKE_KWARGS = {"max_episode_steps", "disable_env_checker", "render_mode"}
DEFAULT_DT = 0.05  # seconds, for environments without an ``unwrapped.dt`` attribute
GYM_NAMESPACE = "mbrax"


def _unknown_task(env_id: str) -> ValueError:
    return ValueError(f"unknown task '{env_id}': not a built-in task nor a registered Gymnasium id")


def _is_lookup_error(error: Exception, env_id: str) -> bool:
    """Whether gymnasium.make failed because ``env_id`` names no environment."""
    if isinstance(error, gymnasium.error.UnregisteredEnv | gymnasium.error.DeprecatedEnv):
        return True
    try:
        parse_env_id(env_id)
    except gymnasium.error.Error:
        return True  # malformed id
    return False


def _discrete(space: Any, name: str) -> int | None:
    """The number of actions of a ``Discrete`` space starting at 0, None for a Box."""
    if not isinstance(space, spaces.Discrete):
        return None
    if int(space.start) != 0:
        raise ValueError(f"{name}: a Discrete action space must start at 0, got {space}")
    return int(space.n)


def _flat_box(space: Any, what: str, name: str) -> spaces.Box:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{name}: the {what} space must be a 1-D Box, got {space}")
    return space


class GymTask:
    """A Gymnasium environment as an mbrax task, stepped in Python (numpy in, numpy out).

    Attributes:
        env: the wrapped Gymnasium environment.
        spec: its :class:`~mbrax.types.TaskSpec`: name the Gymnasium id, sizes and action bounds
            from the Box spaces, ``episode_len`` the given one or else the environment's
            ``max_episode_steps`` (TimeLimit), ``dt`` the environment's ``unwrapped.dt`` if it
            has one, else :data:`DEFAULT_DT` (0.05 s).
        reward, terminated: pure-JAX functions of predicted transitions, for planners (from the
            registry unless given).
        constraints: ``None``; Gymnasium environments declare no constraints.

    ``step`` clips the action to the bounds, and reports ``truncated`` when the environment
    does or when ``spec.episode_len`` steps have been taken since the last reset.
    """

    constraints = None

    def __init__(
        self,
        env: str | gymnasium.Env,
        *,
        reward: RewardFn | None = None,
        terminated: TerminationFn | None = None,
        episode_len: int | None = None,
        **gym_kwargs: Any,
    ):
        owned = isinstance(env, str)
        if owned:
            env_id = env
            options = sorted(set(gym_kwargs) - _MAKE_KWARGS)
            if episode_len is not None:
                gym_kwargs.setdefault("max_episode_steps", int(episode_len))
            try:
                env = gymnasium.make(env_id, **gym_kwargs)
            except gymnasium.error.Error as e:
                if _is_lookup_error(e, env_id):
                    raise _unknown_task(env_id) from e
                raise
        elif gym_kwargs:
            raise TypeError("keyword arguments for gymnasium.make need a Gymnasium id, not an env")
        try:
            self.spec, self.reward, self.terminated = self._describe(
                env, reward, terminated, episode_len
            )
        except Exception:
            if owned:
                env.close()
            raise
        if owned and options and (reward is None or terminated is None):
            warnings.warn(
                f"{self.spec.name} built with {', '.join(options)}: the registered reward and "
                "termination assume the default constructor arguments; pass reward= and "
                "terminated= if these change them",
                stacklevel=2,
            )
        self.env = env
        self._low = np.asarray(self.spec.act_low, np.float64)
        self._high = np.asarray(self.spec.act_high, np.float64)
        self._dtype = env.action_space.dtype
        self._t = 0

    @staticmethod
    def _describe(env, reward, terminated, episode_len):
        env_spec = getattr(env, "spec", None)
        name = env_spec.id if env_spec is not None else type(env.unwrapped).__name__
        obs_space = _flat_box(env.observation_space, "observation", name)
        n_actions = _discrete(env.action_space, name)
        if n_actions is None:
            act_space = _flat_box(env.action_space, "action", name)
            low, high = act_space.low, act_space.high
        else:
            low, high = np.zeros(1), np.full(1, n_actions - 1.0)
        if reward is None or terminated is None:
            try:
                entry = get_gym_reward(name)
            except ValueError:
                if reward is None:
                    raise
                raise ValueError(
                    f"{name}: a reward was given but no termination, and none is registered; "
                    "pass terminated= too (lambda next_obs: jnp.zeros((), bool) if it never "
                    "terminates)"
                ) from None
            reward = entry.reward if reward is None else reward
            terminated = entry.terminated if terminated is None else terminated
        if episode_len is None:
            episode_len = env_spec.max_episode_steps if env_spec is not None else None
        if episode_len is None:
            raise ValueError(f"{name}: no time limit (max_episode_steps); pass episode_len")
        dt = float(getattr(env.unwrapped, "dt", DEFAULT_DT))
        spec = TaskSpec(
            name=name,
            obs_dim=int(obs_space.shape[0]),
            act_dim=int(np.shape(low)[0]),
            act_low=tuple(float(v) for v in low),
            act_high=tuple(float(v) for v in high),
            episode_len=int(episode_len),
            dt=dt,
            num_actions=n_actions,
        )
        return spec, reward, terminated

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode; returns the first observation (float32)."""
        obs, _ = self.env.reset(seed=int(seed))
        self._t = 0
        return np.asarray(obs, np.float32)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool]:
        """Apply ``action``, clipped to the bounds (a discrete one rounded to its index): returns
        (obs, reward, terminated, truncated)."""
        a = np.asarray(action, np.float64).reshape(self.spec.act_dim)
        a = np.clip(a, self._low, self._high)
        if self.spec.num_actions is not None:
            a = int(np.rint(a[0]))
        else:
            a = a.astype(self._dtype)
        obs, reward, terminated, truncated, _ = self.env.step(a)
        self._t += 1
        truncated = bool(truncated) or self._t >= self.spec.episode_len
        return np.asarray(obs, np.float32), float(reward), bool(terminated), truncated

    def close(self) -> None:
        self.env.close()

    def __repr__(self) -> str:
        return f"GymTask({self.spec.name!r})"


def make_gym_task(
    env_id: str,
    *,
    reward: RewardFn | None = None,
    terminated: TerminationFn | None = None,
    episode_len: int | None = None,
    **gym_kwargs: Any,
) -> GymTask | DMCTask:
    """Wrap the Gymnasium environment ``env_id`` as a :class:`GymTask`.

    ``reward`` and ``terminated`` default to the registry's (:func:`get_gym_reward`);
    ``episode_len``, when given, also sets the environment's time limit; ``gym_kwargs`` go to
    ``gymnasium.make``. Raises ValueError for an unknown id, and for an id with no registered
    reward when none is given. A DeepMind Control id (``dmc:<domain>-<task>``) builds a
    :class:`~mbrax.tasks.dmc.DMCTask`, with the same interface (its option: ``action_repeat``).
    """
    if env_id.startswith("dmc:"):
        from mbrax.tasks.dmc import make_dmc_task

        if episode_len is not None:
            raise ValueError(f"{env_id}: the episode length of a DMC task is its own")
        return make_dmc_task(env_id, reward=reward, terminated=terminated, **gym_kwargs)
    return GymTask(
        env_id, reward=reward, terminated=terminated, episode_len=episode_len, **gym_kwargs
    )


class JaxTaskEnv(gymnasium.Env):
    """A pure-JAX :class:`~mbrax.tasks.base.Task` as a Gymnasium environment (numpy outputs).

    Spaces are float32 Boxes: unbounded observations of size ``spec.obs_dim`` and actions within
    the spec's bounds; a discrete task (``spec.num_actions = n``) takes ``Discrete(n)`` actions
    (an int, passed to the task as its index ``action[1]``). ``reset`` draws the task's JAX key
    from the environment's seeded generator, so seeded resets are reproducible. Episodes are
    truncated after ``spec.episode_len`` steps. The task's reset and step are jitted once per
    instance.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: Task, render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError(f"{task.spec.name} does not render (render_mode={render_mode!r})")
        self.render_mode = None
        self.task = task
        spec = task.spec
        self.observation_space = spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
        if spec.num_actions is not None:
            self.action_space = spaces.Discrete(spec.num_actions)
        else:
            self.action_space = spaces.Box(
                np.asarray(spec.act_low, np.float32), np.asarray(spec.act_high, np.float32)
            )
        self._reset = jax.jit(task.reset)
        self._step = jax.jit(task.step)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._state, obs = self._reset(key)
        return np.array(obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = jnp.asarray(np.asarray(action, np.float32).reshape(self.task.spec.act_dim))
        self._state, obs, reward, terminated = self._step(self._state, a)
        truncated = int(self._state.t) >= self.task.spec.episode_len
        return np.array(obs, np.float32), float(reward), bool(terminated), truncated, {}


def make_builtin_jax_env(task_name: str, render_mode: str | None = None, **options) -> JaxTaskEnv:
    """Gymnasium entry point: the built-in task ``task_name`` (built with ``options``)."""
    from mbrax.tasks.registry import BUILTIN_TASKS

    if task_name not in BUILTIN_TASKS:
        raise _unknown_task(task_name)
    return JaxTaskEnv(BUILTIN_TASKS[task_name](**options), render_mode=render_mode)


def register_jax_tasks_with_gymnasium() -> list[str]:
    """Register every built-in task as the Gymnasium id ``mbrax/<name>-v0``; idempotent.

    ``gymnasium.make("mbrax/cartpole-swingup-v0", process_noise=0.1)`` then builds the task with
    the given options. The ids set no ``max_episode_steps``: the environment truncates itself at
    its task's ``episode_len``, which may depend on the options. Returns the ids.
    """
    from mbrax.tasks.registry import BUILTIN_TASKS

    ids = []
    for name in sorted(BUILTIN_TASKS):
        env_id = f"{GYM_NAMESPACE}/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="mbrax.tasks.gym_bridge:make_builtin_jax_env",
                kwargs={"task_name": name},
            )
        ids.append(env_id)
    return ids


__all__ = [
    "DEFAULT_DT",
    "GymTask",
    "JaxTaskEnv",
    "make_builtin_jax_env",
    "make_gym_task",
    "register_jax_tasks_with_gymnasium",
]
