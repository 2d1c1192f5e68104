"""A dynamics model of the contract by kind, for a task: what ``--model`` chooses."""

from __future__ import annotations

from mbrax.models.ensemble import ModelConfig, make_model
from mbrax.models.gp_dynamics import DEFAULT_POINTS, GPDynamics
from mbrax.models.physics_model import physics_dynamics, read_params
from mbrax.tasks.base import Task

KINDS = ("ensemble", "gp", "physics")


def build_model(task, kind: str, ensemble: ModelConfig, key, *, gp_points: int = DEFAULT_POINTS,
                physics_params: str | None = None):  # fmt: skip
    """``(model, params)`` of kind ``ensemble`` (initialised with ``key``), ``gp`` (the prior,
    ``gp_points`` rows) or ``physics`` (the parameters of a `mbrax sysid --out` file, or the
    true ones); params carry the member axis first."""
    spec = task.spec
    if kind == "gp":
        model = GPDynamics(spec.obs_dim, spec.act_dim, gp_points)
        return model, model.init()
    if kind == "physics":
        if not isinstance(task, Task):
            raise ValueError(f"the physics model needs a built-in pure-JAX task; "
                             f"'{spec.name}' is a Gymnasium id")  # fmt: skip
        model = physics_dynamics(task)
        values = None if physics_params is None else read_params(physics_params, task)
        return model, model.params(values)
    model = make_model(ensemble, spec.obs_dim, spec.act_dim)
    return model, model.init(key)


__all__ = ["KINDS", "build_model"]
