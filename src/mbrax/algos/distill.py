"""Distilled MPC with DAgger (Ross, Gordon & Bagnell 2011): a neural policy trained by
supervised regression to imitate a planner on the states the policy itself visits.

One iteration (:meth:`Distill.iterate`) runs ``rollouts`` episodes of the mixture policy
``pi_i = beta_i pi* + (1 - beta_i) pi_student`` (at every step the teacher's action is executed
with probability ``beta_i = beta * beta_decay ** i``, the student's otherwise; ``beta = 1``: the
first iteration acts with the teacher), and the teacher labels every state visited, executed or
not: the states and the teacher's actions join the aggregated dataset. The student
(:class:`mbrax.policies.imitation.Student`, a tanh-bounded MLP) is then fitted, warm-started,
on all of it (``fit_steps`` Adam steps on the squared error in action-box units, its input
normaliser refitted to the data first). Deployment needs no planning: one forward pass.

The teacher is an :class:`mbrax.acting.Actor` built from params (:class:`Teacher`): the
sampling planner through the task's true dynamics from the true state (:func:`oracle_teacher`,
PETS's oracle), iLQR-MPC through the true dynamics on the task's iLQR cost
(:func:`ilqr_teacher`), or PETS's controller through its learned ensemble (the CLI builds it
from a PETS run). The episodes of an iteration are one jitted ``vmap`` of ``acting.episode``;
the teacher's params, the student and ``beta_i`` are arguments, so nothing recompiles.

Everything that changes is :class:`DistillState`, one pytree value (checkpointed by key path).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.algos.distill_config import DistillConfig
from mbrax.data.buffer import ReplayBuffer, buffer_add, buffer_init
from mbrax.planners import ilqr_mpc
from mbrax.planners.config import build_planner
from mbrax.policies.imitation import (
    Student,
    evaluate_student,
    fit_student,
    imitation_loss,
    size_bucket,
    student_actor,
    student_init,
    with_normalizer,
)
from mbrax.rollout import oracle_objective
from mbrax.tasks.base import Task, ilqr_costs
from mbrax.types import Array, PRNGKey, PyTree


class Teacher(NamedTuple):
    """The planner imitated: ``actor(params) -> Actor`` (built inside the jitted episode from
    ``params``, an argument) and its ``params`` (``()`` for the true dynamics)."""

    actor: Callable[[PyTree], acting.Actor]
    params: PyTree
    name: str


def oracle_teacher(task: Task, planner_cfg) -> Teacher:
    """The sampling planner of ``planner_cfg`` through the task's true, noise-free dynamics
    from the true state (the oracle of PETS)."""
    planner = build_planner(planner_cfg, task.spec)

    def make(params):
        def act(pstate, key, obs, task_state):
            objective = oracle_objective(task.dynamics, task.observe, task_state.x,
                                         reward_fn=task.reward, terminated_fn=task.terminated,
                                         constraints_fn=task.constraints)  # fmt: skip
            seq, pstate, _ = planner.plan(pstate, key, obs, objective)
            return seq[0], pstate, ()

        return acting.actor(act, lambda key, obs: planner.init())

    return Teacher(make, (), "oracle")


def ilqr_teacher(task: Task, horizon: int, iterations: int) -> Teacher:
    """iLQR-MPC through the task's true dynamics on its quadratic iLQR cost, its angles modulo
    2 pi (``tasks.base.ilqr_costs``), from the true state."""
    if getattr(task, "ilqr_cost", None) is None:
        raise ValueError(f"teacher ilqr needs a task with an iLQR cost (cartpole-swingup, "
                         f"pendulum-swingup); '{task.spec.name}' has none")  # fmt: skip
    spec = task.spec
    cost, final = ilqr_costs(task, periodic=True)
    mpc = ilqr_mpc(dynamics=task.dynamics, cost=cost, final_cost=final, horizon=horizon,
                   act_dim=spec.act_dim, state_dim=len(task.prior[0]), low=spec.act_low,
                   high=spec.act_high, iterations=iterations)  # fmt: skip

    def make(params):
        def act(ms, key, obs, task_state):
            u, ms, _ = mpc.step(ms, task_state.x)
            return u, ms, ()

        return acting.actor(act, lambda key, obs: mpc.init())

    return Teacher(make, (), "ilqr")


def dataset_capacity(cfg: DistillConfig, spec, iterations: int) -> int:
    """The aggregated dataset's capacity for ``iterations``: their states, padded to a
    :func:`~mbrax.policies.imitation.size_bucket` (so a fit's view of it never depends on it)."""
    return size_bucket(iterations * cfg.rollouts * spec.episode_len)


def mixture_actor(teacher: acting.Actor, student: Student, beta, noise=0.0) -> acting.Actor:
    """DAgger's behaviour policy: the teacher plans at every step (its action is the label);
    the executed action is the teacher's with probability ``beta``, the student's otherwise,
    plus Gaussian noise of std ``noise`` box widths / 2, clipped to the box. Extras:
    ``(label[A], teacher_acted[])``."""

    def act(tstate, key, obs, task_state):
        k_teacher, k_mix, k_noise = jax.random.split(key, 3)
        label, tstate, _ = teacher.act(tstate, k_teacher, obs, task_state)
        use = jax.random.uniform(k_mix) < beta
        a = jnp.where(use, label, student(obs))
        a = a + noise * student.scale * jax.random.normal(k_noise, a.shape, a.dtype)
        low, high = student.centre - student.scale, student.centre + student.scale
        return jnp.clip(a, low, high), tstate, (label, use)

    return acting.Actor(teacher.init, act)


class DistillState(NamedTuple):
    """Everything a distillation run changes, as one pytree (checkpointed by key path)."""

    student: Student
    opt: optax.OptState
    data: ReplayBuffer  # the states visited; ``action`` holds the teacher's label
    key: PRNGKey
    iteration: Array  # int32 []: DAgger iterations done
    labels: Array  # int32 []: teacher calls so far (one per state visited)


class Distill:
    """DAgger on one pure-JAX task: pure functions of :class:`DistillState`. ``iterations``
    sizes the aggregated dataset (``iterations x rollouts x episode_len`` states, padded:
    :func:`dataset_capacity`)."""

    def __init__(self, task: Task, cfg: DistillConfig, teacher: Teacher | None = None, *,
                 iterations: int = 10):  # fmt: skip
        if not isinstance(task, Task):
            raise ValueError("distillation needs a built-in pure-JAX task")
        if iterations <= 0:
            raise ValueError(f"iterations must be positive, got {iterations}")
        self.task, self.cfg = task, cfg
        if teacher is None:
            if cfg.teacher == "oracle":
                teacher = oracle_teacher(task, cfg.planner)
            elif cfg.teacher == "ilqr":
                teacher = ilqr_teacher(task, cfg.ilqr_horizon, cfg.ilqr_iterations)
            else:
                raise ValueError("teacher pets is built from its run: pass it as teacher=")
        self.teacher = teacher
        self.capacity = dataset_capacity(cfg, task.spec, iterations)
        self.tx = optax.adam(cfg.learning_rate)
        self.collect_fn = jax.jit(self._collect)
        self.train_fn = jax.jit(self._train)

    def init(self, key: PRNGKey) -> DistillState:
        """A fresh student, an empty dataset."""
        spec, cfg = self.task.spec, self.cfg
        k_student, key = jax.random.split(key)
        student = student_init(k_student, spec, cfg.hidden, cfg.activation)
        zero = jnp.zeros((), jnp.int32)
        return DistillState(student, self.tx.init(student),
                            buffer_init(self.capacity, spec.obs_dim, spec.act_dim), key, zero,
                            zero)  # fmt: skip

    # -- the pieces of an iteration -----------------------------------------------------------

    def _collect(self, tparams, student, beta, key, first_id):
        n = self.cfg.rollouts
        act = mixture_actor(self.teacher.actor(tparams), student, beta, self.cfg.noise)
        ids = first_id + jnp.arange(n, dtype=jnp.int32)
        run = lambda k, i: acting.episode(self.task, act, k, episode_id=i)  # noqa: E731
        return jax.vmap(run)(jax.random.split(key, n), ids)

    def collect(self, state: DistillState, beta: float, key: PRNGKey) -> acting.Episode:
        """``rollouts`` episodes of the mixture at ``beta`` (fields ``[R, T, ...]``; extras
        ``(labels[R, T, A], teacher_acted[R, T])``)."""
        first = int(state.iteration) * self.cfg.rollouts
        return self.collect_fn(self.teacher.params, state.student, jnp.float32(beta), key,
                               jnp.int32(first))  # fmt: skip

    @staticmethod
    def aggregate(data: ReplayBuffer, eps: acting.Episode) -> ReplayBuffer:
        """``data`` with every valid state of ``eps`` added, labelled with the teacher's action
        (the executed action is not kept)."""
        valid = np.asarray(eps.valid).reshape(-1)
        trs = jax.tree.map(lambda a: np.asarray(a).reshape(-1, *a.shape[2:])[valid],
                           eps.transitions)  # fmt: skip
        labels = np.asarray(eps.extras[0]).reshape(valid.shape[0], -1)[valid]
        return buffer_add(data, jax.tree.map(jnp.asarray, trs._replace(action=labels)))

    def _train(self, student, opt, obs, actions, size, key):
        w = (jnp.arange(obs.shape[0]) < size).astype(jnp.float32)
        before = imitation_loss(student, obs, actions, w)
        student = with_normalizer(student, obs, w)
        student, opt, _ = fit_student(student, opt, self.tx, obs, actions, size, key,
                                      steps=self.cfg.fit_steps,
                                      batch_size=self.cfg.batch_size)  # fmt: skip
        after = imitation_loss(student, obs, actions, w)
        return student, opt, before, after

    def train(self, student: Student, opt, data: ReplayBuffer, key: PRNGKey):
        """The student fitted on the dataset: ``(student, opt, loss_before, loss_after)``. It
        sees the first :func:`size_bucket` rows (compiled once per bucket)."""
        n = int(data.size)
        view = jax.tree.map(lambda a: a[: size_bucket(n)], data.data)
        return self.train_fn(student, opt, view.obs, view.action, jnp.int32(n), key)

    def iterate(self, state: DistillState) -> tuple[DistillState, dict]:
        """One DAgger iteration as a function of the state: collect with the mixture, label,
        aggregate, fit. Returns the new state and the metrics row (losses: the imitation loss on
        the aggregated data of the student that acted, and of the one fitted)."""
        i = int(state.iteration)
        beta = self.cfg.beta_at(i)
        key, k_roll, k_fit = jax.random.split(state.key, 3)
        t0 = time.perf_counter()
        eps = jax.block_until_ready(self.collect(state, beta, k_roll))
        rollout_s = time.perf_counter() - t0
        data = self.aggregate(state.data, eps)
        t1 = time.perf_counter()
        student, opt, before, after = jax.block_until_ready(
            self.train(state.student, state.opt, data, k_fit)
        )
        fit_s = time.perf_counter() - t1
        valid = np.asarray(eps.valid)
        n = int(valid.sum())
        new = DistillState(student, opt, data, key, jnp.asarray(i + 1, jnp.int32),
                           jnp.asarray(int(state.labels) + n, jnp.int32))  # fmt: skip
        row = {"episode": i + 1, "labels": int(new.labels), "beta": beta,
               "teacher_share": float(np.asarray(eps.extras[1])[valid].mean()),
               "rollout_return": float(np.mean(np.asarray(eps.ret))),
               "loss_before": float(before), "loss_after": float(after),
               "dataset": int(data.size), "rollout_s": rollout_s, "fit_s": fit_s}  # fmt: skip
        return new, row

    # -- evaluation and compute per control step ----------------------------------------------

    @functools.partial(jax.jit, static_argnames=("self", "episodes"))
    def _evaluate_teacher(self, params, key, episodes: int):
        keys = jax.random.split(key, episodes)
        act = self.teacher.actor(params)
        return jax.vmap(lambda k: acting.episode(self.task, act, k))(keys).ret

    def evaluate(self, student: Student, key: PRNGKey, episodes: int) -> np.ndarray:
        """Returns ``[episodes]`` of the student (``policies.imitation.evaluate_student``)."""
        return evaluate_student(self.task, student, key, episodes)

    def evaluate_teacher(self, key: PRNGKey, episodes: int) -> np.ndarray:
        """Returns ``[episodes]`` of the teacher alone, from the same start states as
        :meth:`evaluate` with the same key."""
        return np.asarray(self._evaluate_teacher(self.teacher.params, key, int(episodes)),
                          np.float64)  # fmt: skip

    def step_ms(self, student: Student, key: PRNGKey, *, calls: int = 50) -> dict:
        """Wall time per control step of teacher and student, after compile (ms): ``episode``,
        one compiled episode (``lax.scan``: the action and the task's step) over its length,
        the best of three; ``call``, one jitted action from Python (the median of ``calls``
        along an episode, each waited for)."""
        out = {}
        for who, params in (("teacher", self.teacher.params), ("student", student)):
            make = student_actor if who == "student" else self.teacher.actor
            out[f"{who}_episode_ms"] = _episode_ms(self.task, make, params, key)
            out[f"{who}_call_ms"] = _call_ms(self.task, make, params, key, calls)
        return out


def _episode_ms(task: Task, make, params, key) -> float:
    run = jax.jit(lambda p, k: acting.episode(task, make(p), k).ret)
    jax.block_until_ready(run(params, key))  # compile
    best = float("inf")
    for i in range(3):
        k = jax.random.fold_in(key, i)
        t0 = time.perf_counter()
        jax.block_until_ready(run(params, k))
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best / task.spec.episode_len


def _call_ms(task: Task, make, params, key, calls: int) -> float:
    act = jax.jit(lambda p, s, k, obs, ts: make(p).act(s, k, obs, ts)[:2])
    init = jax.jit(lambda p, k, obs: make(p).init(k, obs))
    step = jax.jit(task.step)
    ts, obs = jax.jit(task.reset)(key)
    s = init(params, key, obs)
    jax.block_until_ready(act(params, s, key, obs, ts))  # compile
    times = []
    for i in range(calls):
        k = jax.random.fold_in(key, i)
        t0 = time.perf_counter()
        a, s = jax.block_until_ready(act(params, s, k, obs, ts))
        times.append(time.perf_counter() - t0)
        ts, obs, _, _ = step(ts, a)
    return 1e3 * float(np.median(times))


__all__ = ["Distill", "DistillConfig", "DistillState", "Teacher", "dataset_capacity",
           "ilqr_teacher", "mixture_actor", "oracle_teacher"]  # fmt: skip
