"""A physical model (:mod:`mbrax.models.physics`) behind the model contract, in a task's terms.

The prediction for an observation is: the task's physical state of it (``task.state_from_obs``),
one step of the manipulator equations with the given parameters (RK4), and the task's
observation of the result. It is deterministic (zero variance). Params are the system's
parameter NamedTuple (``CartPoleParams``, ...) with a member axis of 1: identified parameters
(``mbrax sysid --out FILE``, read by :func:`read_params`) or the true ones.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp

from mbrax.models import physics
from mbrax.models.base import Prediction, prediction, single
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey

# a task's ``system`` field -> its parameter NamedTuple (defaults: the tasks' true values)
SYSTEM_PARAMS = {"cartpole": physics.CartPoleParams, "pendulum": physics.PendulumParams}


def task_params(task: Task) -> NamedTuple:
    """The true physical parameters of a task with a physical system (``task.system``)."""
    if task.system not in SYSTEM_PARAMS:
        raise ValueError(
            f"'{task.spec.name}' has no physical model; tasks with one: those of the systems "
            f"{', '.join(sorted(SYSTEM_PARAMS))} (cartpole-swingup, pendulum-swingup, ...)"
        )
    return SYSTEM_PARAMS[task.system]()


class PhysicsDynamics(NamedTuple):
    """The manipulator equations of ``template``'s system as a dynamics model of a task."""

    obs_dim: int
    act_dim: int
    template: Any  # an instance of the system's params NamedTuple (its type picks the system)
    state_from_obs: Any
    observe: Any
    dt: float
    substeps: int = 2

    # class attributes, not fields: what the model contract asks of every model
    probabilistic = False
    has_reward = False
    has_termination = False

    def predict(self, p, obs: Array, action: Array, *, key: PRNGKey | None = None) -> Prediction:
        del key  # deterministic
        params = type(self.template)(*p)
        x = physics.from_task_state(self.template, self.state_from_obs(obs))
        x2 = physics.step(params, x, action, self.dt, "rk4", self.substeps)
        obs2 = self.observe(physics.to_task_state(self.template, x2)).astype(obs.dtype)
        return prediction(obs2, jnp.zeros_like(obs2))

    def params(self, values: NamedTuple | None = None):
        """Model params (member axis of 1) for these physical parameters (default: true)."""
        values = self.template if values is None else values
        return single(type(self.template)(*(jnp.float32(v) for v in values)))


def physics_dynamics(task: Task, *, substeps: int = 2) -> PhysicsDynamics:
    """The physics model of ``task`` (its system, observation map and time step)."""
    template = task_params(task)
    if task.state_from_obs is None:
        raise ValueError(f"'{task.spec.name}' cannot recover its state from an observation")
    spec = task.spec
    return PhysicsDynamics(spec.obs_dim, spec.act_dim, template, task.state_from_obs,
                           task.observe, spec.dt, substeps)  # fmt: skip


def read_params(path: str | Path, task: Task) -> NamedTuple:
    """The physical parameters a ``mbrax sysid --out FILE`` run saved for ``task``: its
    estimates, then the values the fit held (its ``params``: ``--fixed`` ones and the defaults
    of a fit from data) for the parameters it did not identify, and the task's own values for
    any the file does not name."""
    path = Path(path)
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"no parameter file {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ValueError(f"{path} is not a JSON file of `mbrax sysid --out`") from None
    if not isinstance(saved, dict) or not isinstance(saved.get("estimates"), dict):
        raise ValueError(f"{path} holds no 'estimates' (write it with `mbrax sysid --out`)")
    template = task_params(task)
    if saved.get("system", task.system) != task.system:
        raise ValueError(f"{path} identifies a {saved['system']}, not the {task.system} of "
                         f"'{task.spec.name}'")  # fmt: skip
    held = saved.get("params", {})
    if not isinstance(held, dict):
        raise ValueError(f"{path}: 'params' is not a table of parameter values")
    values = {**held, **saved["estimates"]}
    unknown = [k for k in values if k not in template._fields]
    if unknown:
        raise ValueError(f"{path}: unknown parameter(s) {', '.join(unknown)} for {task.system}")
    try:
        return template._replace(**{k: float(v) for k, v in values.items()})
    except (TypeError, ValueError):
        raise ValueError(f"{path}: a parameter value is not a number") from None


__all__ = ["SYSTEM_PARAMS", "PhysicsDynamics", "physics_dynamics", "read_params", "task_params"]
