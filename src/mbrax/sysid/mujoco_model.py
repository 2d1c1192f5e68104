"""MuJoCo models as parameterised simulators: which fields can be fitted, reading and writing
them, and simulating recorded experiments (the pieces :mod:`mbrax.sysid.mujoco_fit` searches
with).

Units are MuJoCo's (SI in the models here): ``body_mass`` in kg, ``dof_damping`` in N s/m
(slide) or N m s/rad (hinge), ``actuator_gear`` in the transmission's units per unit control.
Changing ``body_mass`` rescales ``body_inertia`` by the same factor (a uniform change of
density: the shape stays, the mass moves) unless the parameter says ``scale_inertia=False``.

This module is NumPy/MuJoCo (CPU) code; it does not use JAX. ``mujoco.rollout`` is used for
the batched simulations when the bindings provide it (a plain ``mj_step`` loop otherwise).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import mujoco
import numpy as np

try:  # the batched, optionally multi-threaded rollout of MuJoCo >= 3.1
    from mujoco import rollout as _mj_rollout
except ImportError:  # pragma: no cover - older bindings
    _mj_rollout = None

# the fields that can be fitted -> the kind of object their name refers to
_FIELDS = {
    "body_mass": mujoco.mjtObj.mjOBJ_BODY,
    "dof_damping": mujoco.mjtObj.mjOBJ_JOINT,  # every dof of the named joint
    "dof_armature": mujoco.mjtObj.mjOBJ_JOINT,
    "dof_frictionloss": mujoco.mjtObj.mjOBJ_JOINT,
    "jnt_stiffness": mujoco.mjtObj.mjOBJ_JOINT,
    "actuator_gear": mujoco.mjtObj.mjOBJ_ACTUATOR,  # gear[0], the scalar of joint transmissions
}
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class Param(NamedTuple):
    """One fitted parameter: a model field and the name of the body, joint or actuator.

    ``Param("body_mass", "pole")``, ``Param("dof_damping", "hinge")`` (all dofs of the joint
    ``hinge``), ``Param("actuator_gear", "slide")``; a plain tuple ``("body_mass", "pole")``
    works wherever a ``Param`` does.
    """

    field: str
    name: str
    scale_inertia: bool = True  # body_mass only: rescale body_inertia with the mass


class ResolvedParam(NamedTuple):
    param: Param
    index: int  # body / joint / actuator id
    rows: np.ndarray  # the rows of the field written (dof indices for dof_* fields)


Spec = Sequence[Param | tuple]


class Trajectory(NamedTuple):
    """A recorded experiment: ``states[T + 1, nq + nv]`` = (qpos, qvel) at every step, the
    initial state first, and the controls ``controls[T, nu]`` applied between them."""

    states: np.ndarray
    controls: np.ndarray


def _as_param(entry) -> Param:
    if isinstance(entry, Param):
        return entry
    if isinstance(entry, str) or not 2 <= len(entry) <= 3:
        raise ValueError(f"a parameter is (field, name[, scale_inertia]), got {entry!r}")
    return Param(*entry)


def resolve_spec(model: mujoco.MjModel, spec: Spec) -> tuple[ResolvedParam, ...]:
    """Map each (field, name) to its MuJoCo id (``mujoco.mj_name2id``) and rows of the field."""
    resolved = []
    for entry in spec:
        p = _as_param(entry)
        if p.field not in _FIELDS:
            raise ValueError(f"unsupported field {p.field!r}; choose one of {sorted(_FIELDS)}")
        obj = _FIELDS[p.field]
        index = mujoco.mj_name2id(model, obj, p.name)
        if index < 0:
            kind = str(obj).split("_")[-1].lower()
            raise ValueError(f"{p.field}: the model has no {kind} named {p.name!r}")
        if p.field.startswith("dof_"):
            start = model.jnt_dofadr[index]
            end = model.jnt_dofadr[index + 1] if index + 1 < model.njnt else model.nv
            rows = np.arange(start, end)
        else:
            rows = np.array([index])
        if p.field == "body_mass" and p.scale_inertia and model.body_mass[index] <= 0:
            raise ValueError(f"body {p.name!r} has no mass to rescale its inertia from")
        resolved.append(ResolvedParam(p, int(index), rows))
    keys = [(r.param.field, r.param.name) for r in resolved]
    if len(set(keys)) != len(keys):
        raise ValueError(f"a parameter is listed twice in {keys}")
    return tuple(resolved)


def get_values(model: mujoco.MjModel, spec: Spec) -> np.ndarray:
    """The current values of the parameters in ``model``, ``[n]`` (first dof of a joint)."""
    out = []
    for r in resolve_spec(model, spec):
        field = getattr(model, r.param.field)
        out.append(field[r.rows[0], 0] if r.param.field == "actuator_gear" else field[r.rows[0]])
    return np.asarray(out, dtype=np.float64)


def _write(model, reference, resolved, values, data=None) -> None:
    """Write ``values`` into ``model``; inertia is rescaled relative to ``reference``."""
    for r, v in zip(resolved, values, strict=True):
        p = r.param
        if p.field == "actuator_gear":
            model.actuator_gear[r.index, 0] = v
        elif p.field == "body_mass":
            model.body_mass[r.index] = v
            if p.scale_inertia:
                ratio = v / reference.body_mass[r.index]
                model.body_inertia[r.index] = reference.body_inertia[r.index] * ratio
        else:
            getattr(model, p.field)[r.rows] = v
    if any(r.param.field == "body_mass" for r in resolved):
        # the derived constants (subtree masses, inverse weights, ...) follow the masses
        mujoco.mj_setConst(model, mujoco.MjData(model) if data is None else data)


def with_values(model: mujoco.MjModel, params_values: Mapping) -> mujoco.MjModel:
    """A copy of ``model`` with ``{(field, name): value}`` written into it (body inertia
    rescaled with the mass, see :class:`Param`)."""
    params_values = dict(params_values or {})
    resolved = resolve_spec(model, list(params_values))
    values = np.asarray(list(params_values.values()), dtype=np.float64)
    if not np.all(np.isfinite(values) & (values > 0)):
        raise ValueError(f"parameter values must be positive and finite, got {values}")
    out = copy.copy(model)
    _write(out, model, resolved, values)
    return out


def _check_controls(model, controls, what="controls") -> np.ndarray:
    controls = np.asarray(controls, dtype=np.float64)
    if controls.ndim == 1 and model.nu == 1:
        controls = controls[:, None]
    if controls.ndim != 2 or controls.shape[1] != model.nu or controls.shape[0] < 1:
        raise ValueError(
            f"{what} must have shape [T, nu] = [T >= 1, {model.nu}], got {controls.shape}"
        )
    return controls


def _initial_state(model, data, qpos0, qvel0) -> np.ndarray:
    qpos0 = np.asarray(qpos0, dtype=np.float64).reshape(-1)
    qvel0 = np.asarray(qvel0, dtype=np.float64).reshape(-1)
    if qpos0.shape != (model.nq,) or qvel0.shape != (model.nv,):
        raise ValueError(
            f"qpos0, qvel0 must have nq = {model.nq}, nv = {model.nv} entries, "
            f"got {qpos0.shape[0]}, {qvel0.shape[0]}"
        )
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos0
    data.qvel[:] = qvel0
    state = np.empty(mujoco.mj_stateSize(model, _FULL))
    mujoco.mj_getState(model, data, state, _FULL)
    return state


def _rollout(models, datas, initial_states, controls, pool=None) -> np.ndarray:
    """(qpos, qvel) after each of the T steps, ``[B, T, nq + nv]``, one model per row."""
    m0 = models[0]
    nx = m0.nq + m0.nv
    if _mj_rollout is not None:
        if pool is not None:
            state, _ = pool.rollout(list(models), datas, initial_states, controls)
        else:
            state, _ = _mj_rollout.rollout(list(models), datas, initial_states, controls)
        return state[:, :, 1 : 1 + nx]  # full physics state = (time, qpos, qvel, act, ...)
    out = np.empty((len(models), controls.shape[1], nx))  # pragma: no cover - old bindings
    for b, m in enumerate(models):  # pragma: no cover
        d = datas[0]
        mujoco.mj_setState(m, d, initial_states[b], _FULL)
        for t in range(controls.shape[1]):
            d.ctrl[:] = controls[b, t]
            mujoco.mj_step(m, d)
            out[b, t, : m.nq], out[b, t, m.nq :] = d.qpos, d.qvel
    return out


def simulate(
    model: mujoco.MjModel,
    params_values: Mapping | None,
    qpos0: np.ndarray,
    qvel0: np.ndarray,
    controls: np.ndarray,
) -> np.ndarray:
    """Roll ``model`` with ``params_values`` ({(field, name): value}, or None for the model as
    it is) from (qpos0[nq], qvel0[nv]) under ``controls[T, nu]`` (held for one ``mj_step`` of
    ``model.opt.timestep`` each). Returns ``states[T + 1, nq + nv]`` = (qpos, qvel), the
    initial state first. ``model`` itself is not changed; activations start at zero."""
    m = with_values(model, params_values) if params_values else model
    controls = _check_controls(m, controls)
    data = mujoco.MjData(m)
    s0 = _initial_state(m, data, qpos0, qvel0)
    states = _rollout([m], [data], s0[None], controls[None])[0]
    return np.concatenate([s0[None, 1 : 1 + m.nq + m.nv], states], axis=0)


def record(
    model: mujoco.MjModel,
    qpos0: np.ndarray,
    qvel0: np.ndarray,
    controls: np.ndarray,
    params_values: Mapping | None = None,
) -> Trajectory:
    """Simulate an experiment and keep it as a :class:`Trajectory` (states and controls)."""
    states = simulate(model, params_values, qpos0, qvel0, controls)
    return Trajectory(states, _check_controls(model, controls))


CARTPOLE_XML = """
<mujoco model="mbrax_mujoco_fit_cartpole">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="cart">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.2"/>
      <geom name="cart" type="box" size="0.1 0.05 0.05" mass="1.0"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 0.6" size="0.02" mass="0.3"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="slide" joint="slider" gear="10" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""
"""A cart on a slider (``slider``, damping 0.2 N s/m, cart 1 kg) with a hinged 0.6 m capsule
pole (``hinge``, damping 0.05 N m s/rad, pole 0.3 kg; qpos = 0 is upright) and a motor
``slide`` on the slider (gear 10 N per unit control, controls in [-1, 1]); dt = 0.01 s,
no contacts or joint limits. State (qpos, qvel) = (x, theta, xdot, thetadot)."""


def cartpole_model(params_values: Mapping | None = None) -> mujoco.MjModel:
    """The :data:`CARTPOLE_XML` model, optionally with {(field, name): value} written in."""
    model = mujoco.MjModel.from_xml_string(CARTPOLE_XML)
    return with_values(model, params_values) if params_values else model
