"""The built-in pure-JAX tasks by name."""

from __future__ import annotations

from mbrax.tasks.base import Measurement, Task, partially_observed
from mbrax.tasks.car import car_obstacles
from mbrax.tasks.cartpole import cartpole_swingup, cartpole_swingup_sparse
from mbrax.tasks.cartpole_track import cartpole_track, cartpole_track_terminal
from mbrax.tasks.discrete import cartpole_swingup_discrete
from mbrax.tasks.dmc import is_dmc_id, make_dmc_task
from mbrax.tasks.pendulum import pendulum_swingup
from mbrax.tasks.point_mass import point_mass
from mbrax.tasks.rally import rally_task
from mbrax.tasks.wall import wall_task

# name -> factory(**options) -> Task. Options every factory takes: process_noise, obs_noise and
# heteroskedastic (process noise on the velocities, proportional to the angular speed).
# cartpole-swingup-discrete has discrete actions (``spec.num_actions`` force levels, option
# ``levels``; ``tasks.discrete``).
BUILTIN_TASKS = {
    "car-obstacles": car_obstacles,
    "cartpole-swingup": cartpole_swingup,
    "cartpole-swingup-discrete": cartpole_swingup_discrete,
    "cartpole-swingup-sparse": cartpole_swingup_sparse,
    "cartpole-track": cartpole_track,
    "cartpole-track-terminal": cartpole_track_terminal,
    "pendulum-swingup": pendulum_swingup,
    "point-mass": point_mass,
    "rally": rally_task,
    "wall": wall_task,
}


# What an agent may observe of a built-in task: the state vector, the measurement of its
# positions and angles only (the tasks with a ``positions`` field: cartpole-swingup,
# pendulum-swingup, wall), or pixels: the frame uint8[64, 64, 3] of the task's renderer
# (``render.PIXEL_RENDERERS``: car-obstacles, cartpole-swingup, pendulum-swingup, wall).
OBS_MODES = ("state", "positions", "pixels")


def make(name: str, *, obs: str = "state", **options) -> Task:
    """Build a built-in pure-JAX task by name (see :data:`BUILTIN_TASKS`) observed as ``obs``
    (see :data:`OBS_MODES`). ``options`` go to the task's factory: process_noise, obs_noise,
    heteroskedastic for every task, dt and episode_len for some. With ``obs="positions"``,
    ``obs_noise`` is the std of the measurement noise. With ``obs="pixels"`` reset and step
    return the frame ``uint8[64, 64, 3]`` (``task.measurement.shape``) while ``spec.obs_dim``
    stays the state observation's size (that rewards and the oracle use). A DeepMind Control id
    (``dmc:<domain>-<task>``, observed as ``state`` or ``pixels``) builds a
    :class:`~mbrax.tasks.dmc.DMCTask` (a Python-stepped task like ``GymTask``, not a pure-JAX
    one) with ``options`` ``action_repeat`` (default 1)."""
    if is_dmc_id(name):
        if obs not in ("state", "pixels"):
            raise ValueError(f"{name} observes its state or pixels, not '{obs}'")
        return make_dmc_task(name, obs=obs, **options)
    if name not in BUILTIN_TASKS:
        raise ValueError(
            f"unknown task '{name}'; built-in tasks: {', '.join(sorted(BUILTIN_TASKS))}"
        )
    if obs not in OBS_MODES:
        raise ValueError(f"unknown observation mode '{obs}'; {name} observes: "
                         f"{', '.join(OBS_MODES)}")  # fmt: skip
    if obs == "state":
        return BUILTIN_TASKS[name](**options)
    noise = options.pop("obs_noise", 0.0)
    return observed(BUILTIN_TASKS[name](**options), obs, noise)


def observed(task: Task, obs: str, obs_noise: float = 0.0) -> Task:
    """``task`` (built with noise-free observations) observed as ``obs`` with measurement
    noise of std ``obs_noise``."""
    if obs == "state":
        raise ValueError("observed() takes a measurement mode; 'state' is the task itself")
    if obs == "pixels":
        return partially_observed(task, pixel_measurement(task, obs_noise))
    measurement = getattr(task, obs, None)
    if measurement is None:
        with_it = sorted(n for n, f in BUILTIN_TASKS.items() if getattr(f(), obs) is not None)
        raise ValueError(f"'{task.spec.name}' has no '{obs}' measurement; tasks with one: "
                         f"{', '.join(with_it)}")  # fmt: skip
    return partially_observed(task, measurement, obs_noise)


def pixel_measurement(task: Task, obs_noise: float = 0.0) -> Measurement:
    """The :class:`Measurement` of pixel observations: ``g(x)``, the task's 64 x 64 frame of
    ``observe(x)`` (``render.PIXEL_RENDERERS``), ``uint8[64, 64, 3]``. ValueError, one line,
    for a task without a renderer or with measurement noise asked for."""
    from mbrax.tasks.render import PIXEL_RENDERERS, PIXEL_SHAPE

    render = PIXEL_RENDERERS.get(task.spec.name)
    if render is None:
        raise ValueError(f"'{task.spec.name}' has no pixel renderer; tasks with one: "
                         f"{', '.join(sorted(PIXEL_RENDERERS))}")  # fmt: skip
    if obs_noise:
        raise ValueError(f"pixel observations take no measurement noise (obs_noise={obs_noise})")
    observe = task.observe
    return Measurement(lambda x: render(observe(x)), shape=PIXEL_SHAPE)
