"""Derivative-free identification of MuJoCo model parameters by the cross-entropy method.

The lecture's "mujoco -> CEM" idea: treat the simulator as a black box, sample candidate
physical parameters, simulate the recorded experiments with each candidate and keep the ones
whose simulated trajectories match the recordings best. No gradients of the simulator are
needed, so any ``mujoco.MjModel`` field can be fitted (here: body masses, joint damping,
armature, stiffness, friction loss and actuator gears).

The search runs the cross-entropy method (CEM; Rubinstein 1999, "The cross-entropy method for
combinatorial and continuous optimization"; Rubinstein & Kroese 2004, *The Cross-Entropy
Method*) over the log-parameters phi = log(theta), with a Gaussian N(mu, C) whose samples are
clipped to log-bounds. Each iteration draws ``population`` candidates, evaluates

    L(theta) = 1/N sum_trajectories sum_{t=1..T} sum_d ((x_sim[t, d] - x_rec[t, d]) / s_d)^2,

(the sum of squared state errors, scaled per state dimension by ``s_d`` and divided by the
number N of compared entries; the initial states, equal by construction, are left out) and
refits mu and C to the ``elites`` best. Every trajectory is re-simulated from its own recorded
initial state (qpos, qvel) under its own recorded controls: an open-loop output-error fit.
Since theta = exp(phi), the parameters stay positive and sqrt(diag C) is a relative spread
(0.05 is about +-5%).

By default C is a full covariance, measured about the previous mean (the rank-mu update of
CMA-ES; Hansen 2016, "The CMA evolution strategy: a tutorial") and smoothed,
mu, C <- 0.5 old + 0.5 elite statistics. The classic CEM (diagonal, about the elites' own mean,
no smoothing; ``covariance="diag", centre="elites", smoothing=0``) contracts faster than it
travels along the elongated valleys that correlated parameters make (pole mass with hinge
damping, say) and stalls: on the cart-pole of the tests, after 30 iterations it stops up to
~50% off (the weakly excited slider damping; the masses ~15%), where the default is within 0.1%.

Units are MuJoCo's (SI in the models here): ``body_mass`` in kg, ``dof_damping`` in N s/m
(slide) or N m s/rad (hinge), ``actuator_gear`` in the transmission's units per unit control.
Changing ``body_mass`` rescales ``body_inertia`` by the same factor (a uniform change of
density: the shape stays, the mass moves) unless the parameter says ``scale_inertia=False``.

Identifiability: scaling every mass, inertia, armature, damping, stiffness and gear by a factor
leaves the motion of a model unchanged under gravity and the same controls (all terms of
M(q) qdd + c(q, qd) + g(q) + D qd = G u scale together), so at least one of them must be known:
fix the gear (or one mass) and fit the rest.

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


class MujocoFitResult(NamedTuple):
    spec: tuple[Param, ...]
    values: np.ndarray  # [n] the best parameters found, physical units
    params: dict  # {(field, name): value} of ``values``, for :func:`simulate`
    loss: float  # L(values)
    mean: np.ndarray  # [n] exp of the final CEM mean
    std: np.ndarray  # [n] final elite std of log theta (~ relative spread)
    loss_history: np.ndarray  # [iterations] the best loss of each iteration's population
    elite_loss_history: np.ndarray  # [iterations] the mean loss of each iteration's elites
    mean_history: np.ndarray  # [iterations + 1, n] exp(mu), the initial guess first
    std_history: np.ndarray  # [iterations + 1, n] sigma, init_std first
    state_scale: np.ndarray  # [nq + nv] the s_d the errors were divided by
    evaluations: int  # candidates simulated (each over all trajectories)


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


def _check_trajectories(model, trajectories) -> list[Trajectory]:
    if isinstance(trajectories, Trajectory):
        trajectories = [trajectories]
    out = []
    nx = model.nq + model.nv
    for i, traj in enumerate(trajectories):
        states, controls = (np.asarray(a, dtype=np.float64) for a in traj)
        if states.ndim != 2 or states.shape[1] != nx or states.shape[0] < 2:
            raise ValueError(
                f"trajectory {i}: states must have shape [T + 1, nq + nv] = [T + 1 >= 2, {nx}],"
                f" got {states.shape}"
            )
        controls = _check_controls(model, controls, f"trajectory {i}: controls")
        if controls.shape[0] != states.shape[0] - 1:
            raise ValueError(
                f"trajectory {i}: {states.shape[0]} states need {states.shape[0] - 1} controls "
                f"(states[T + 1], controls[T]), got {controls.shape[0]}"
            )
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls))):
            raise ValueError(f"trajectory {i}: states and controls must be finite")
        out.append(Trajectory(states, controls))
    if not out:
        raise ValueError("need at least one trajectory")
    return out


def fit_mujoco_params(
    model: mujoco.MjModel,
    spec: Spec,
    trajectories: Sequence[Trajectory | tuple],
    *,
    population: int = 64,
    elites: int = 8,
    iterations: int = 20,
    init_std: float | Sequence[float] = 0.5,
    seed: int = 0,
    bounds: Sequence[tuple[float, float]] | None = None,
    init: Sequence[float] | None = None,
    state_scale: Sequence[float] | None = None,
    smoothing: float = 0.5,
    covariance: str = "full",
    centre: str = "previous",
    min_std: float = 0.0,
    threads: int = 1,
) -> MujocoFitResult:
    """Fit the parameters ``spec`` of ``model`` to recorded trajectories by CEM.

    Args:
      model: the ``mujoco.MjModel`` to identify; its values of the fitted fields are the
        initial guess (unless ``init``); it is not changed.
      spec: the parameters, ``[("body_mass", "pole"), ("dof_damping", "hinge"), ...]``
        (see :class:`Param`).
      trajectories: :class:`Trajectory` s (or (states, controls) pairs) with
        ``states[T + 1, nq + nv]`` (qpos, qvel; the first row is the initial state the fit
        re-simulates from) and ``controls[T, nu]``; T may differ between trajectories.
      population, elites: candidates per iteration and how many best of them refit the
        sampling distribution.
      iterations: CEM iterations (``population * iterations`` candidates, each simulated
        over all trajectories).
      init_std: initial std of log theta (0.5: about a factor e^0.5 = 1.65 either way);
        a scalar or one per parameter.
      seed: of the NumPy generator; the fit is deterministic given it.
      bounds: ``(low, high)`` per parameter in physical units (> 0); default: a factor 10
        around the initial guess. Samples are clipped to them in log space.
      init: initial guess ``[n]`` in physical units instead of the model's values.
      state_scale: ``s_d`` per state dimension ``[nq + nv]``; default: the std of the
        recorded states over all trajectories and steps (1 where a dimension is constant).
      smoothing: mu, cov <- smoothing * old + (1 - smoothing) * elite statistics.
      covariance: ``"full"`` (the elites' covariance: the search follows correlated valleys,
        e.g. pole mass vs hinge damping) or ``"diag"`` (per-parameter variances only).
      centre: the elites' spread is measured about the ``"previous"`` mean (the rank-mu
        covariance update of CMA-ES, Hansen 2016, "The CMA evolution strategy: a tutorial":
        the distribution stretches along the direction it moves in) or about the
        ``"elites"``' own mean (the classic CEM, which shrinks faster than it moves in an
        elongated valley and can stall short of the minimum).
      min_std: floor on sigma (keeps the search from collapsing early; 0: none).
      threads: worker threads of ``mujoco.rollout`` (1: in the calling thread).

    Returns:
      :class:`MujocoFitResult`: ``values`` (the lowest-loss candidate evaluated, the final
      mean included) and ``params`` (the same as {(field, name): value}), the per-iteration
      ``loss_history`` and ``elite_loss_history``, the final elite ``std`` of log theta (a
      spread of the search, not a standard error), the mean/std histories and the
      ``state_scale`` used.
    """
    resolved = resolve_spec(model, spec)
    params = tuple(r.param for r in resolved)
    n = len(resolved)
    if n == 0:
        raise ValueError("spec lists no parameters")
    if not 1 <= elites <= population:
        raise ValueError(f"need 1 <= elites <= population, got {elites}, {population}")
    if iterations < 1:
        raise ValueError(f"need iterations >= 1, got {iterations}")
    if covariance not in ("full", "diag"):
        raise ValueError(f"covariance must be 'full' or 'diag', got {covariance!r}")
    if centre not in ("previous", "elites"):
        raise ValueError(f"centre must be 'previous' or 'elites', got {centre!r}")
    if not 0.0 <= smoothing < 1.0:
        raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
    trajs = _check_trajectories(model, trajectories)

    x0 = get_values(model, spec) if init is None else np.asarray(init, dtype=np.float64)
    if x0.shape != (n,) or not np.all(np.isfinite(x0) & (x0 > 0)):
        raise ValueError(f"the initial guess must be {n} positive values, got {x0}")
    if bounds is None:
        lo, hi = x0 / 10.0, x0 * 10.0
    else:
        b = np.asarray(bounds, dtype=np.float64)
        if b.shape != (n, 2) or not np.all((b[:, 0] > 0) & (b[:, 0] < b[:, 1])):
            raise ValueError(f"bounds must be {n} pairs 0 < low < high, got {bounds}")
        lo, hi = b[:, 0], b[:, 1]
    log_lo, log_hi = np.log(lo), np.log(hi)
    mu = np.clip(np.log(x0), log_lo, log_hi)
    sigma = np.broadcast_to(np.asarray(init_std, dtype=np.float64), (n,)).copy()
    if not np.all(sigma > 0):
        raise ValueError(f"init_std must be positive, got {init_std}")
    cov = np.diag(sigma**2)

    all_states = np.concatenate([t.states for t in trajs], axis=0)
    if state_scale is None:
        scale = all_states.std(axis=0)
        scale = np.where(scale > 1e-12, scale, 1.0)
    else:
        scale = np.asarray(state_scale, dtype=np.float64)
        if scale.shape != (model.nq + model.nv,) or not np.all(scale > 0):
            raise ValueError(f"state_scale must be {model.nq + model.nv} positive values")
    n_entries = sum(t.controls.shape[0] for t in trajs) * scale.size

    # One private model per candidate (the caller's model is never written) and the initial
    # states of the recordings (full physics state vectors for mujoco.rollout).
    reference = copy.copy(model)
    models = [copy.copy(model) for _ in range(population)]
    datas = [mujoco.MjData(model) for _ in range(max(1, threads))]
    nq = model.nq
    s0 = np.stack(
        [_initial_state(model, datas[0], t.states[0, :nq], t.states[0, nq:]) for t in trajs]
    )

    pool = None
    if _mj_rollout is not None and threads > 1:
        pool = _mj_rollout.Rollout(nthread=threads)

    def losses(log_values: np.ndarray) -> np.ndarray:
        batch = models[: len(log_values)]
        for m, lv in zip(batch, log_values, strict=True):
            _write(m, reference, resolved, np.exp(lv), datas[0])
        total = np.zeros(len(batch))
        for k, t in enumerate(trajs):
            controls = np.broadcast_to(t.controls, (len(batch), *t.controls.shape))
            sim = _rollout(batch, datas, np.repeat(s0[k][None], len(batch), 0),
                           np.ascontiguousarray(controls), pool)  # fmt: skip
            err = (sim - t.states[None, 1:]) / scale
            total += np.einsum("btd,btd->b", err, err)
        total /= n_entries
        return np.where(np.isfinite(total), total, np.inf)

    rng = np.random.default_rng(seed)
    best_loss, best = np.inf, mu.copy()
    loss_hist, elite_hist = [], []
    mean_hist, std_hist = [np.exp(mu)], [sigma.copy()]
    try:
        for _ in range(iterations):
            # sample N(mu, cov) through a symmetric square root (robust to a singular cov)
            w, v = np.linalg.eigh(cov)
            root = (v * np.sqrt(np.maximum(w, 0.0))) @ v.T
            samples = mu + rng.standard_normal((population, n)) @ root
            samples = np.clip(samples, log_lo, log_hi)
            loss = losses(samples)
            order = np.argsort(loss, kind="stable")
            elite = samples[order[:elites]]
            if loss[order[0]] < best_loss:
                best_loss, best = float(loss[order[0]]), samples[order[0]].copy()
            loss_hist.append(float(loss[order[0]]))
            elite_hist.append(float(np.mean(loss[order[:elites]])))
            dev = elite - (mu if centre == "previous" else elite.mean(axis=0))
            stat = dev.T @ dev / elites
            if covariance == "diag":
                stat = np.diag(np.diag(stat))
            cov = smoothing * cov + (1.0 - smoothing) * stat
            cov += np.diag(np.maximum(min_std**2 - np.diag(cov), 0.0))
            mu = smoothing * mu + (1.0 - smoothing) * elite.mean(axis=0)
            sigma = np.sqrt(np.diag(cov))
            mean_hist.append(np.exp(mu))
            std_hist.append(sigma.copy())
        final = float(losses(mu[None])[0])
        if final < best_loss:
            best_loss, best = final, mu.copy()
    finally:
        if pool is not None:
            pool.close()

    values = np.exp(best)
    return MujocoFitResult(
        spec=params,
        values=values,
        params={(p.field, p.name): float(v) for p, v in zip(params, values, strict=True)},
        loss=best_loss,
        mean=np.exp(mu),
        std=sigma,
        loss_history=np.asarray(loss_hist),
        elite_loss_history=np.asarray(elite_hist),
        mean_history=np.stack(mean_hist),
        std_history=np.stack(std_hist),
        state_scale=scale,
        evaluations=population * iterations + 1,
    )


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
