"""PlaNet (Hafner et al., ICML 2019, "Learning Latent Dynamics for Planning from Pixels") on a
pure-JAX task observed as pixels, positions or its state.

The world model is :mod:`mbrax.models.latent` (the RSSM with a Gaussian latent, the encoder
and decoder of the observation, a reward head; trained on the ELBO of chunks of stored
episodes). The agent acts by planning in its latent space: each step it filters the model
state on the new observation, ``s_t = filter(s_(t-1), a_(t-1), o_t)`` (the posterior's mode),
then runs the sampling planner (CEM by default) on the objective
``rollout.model_objective(LatentDynamics(cfg), single(wm), s_t, reward_fn=None)``: the
candidates' returns are the learned reward along the prior's imagined states. The first
planned action, plus Gaussian exploration noise of std ``action_noise`` (clipped to the
bounds), is executed; the planner's shifted mean warm-starts the next step.

The loop (:meth:`PlaNet.iterate`), one episode an iteration: ``seed_episodes`` episodes of
uniformly random actions, then repeat (the updates once the replay holds a
chunk of ``length`` steps): ``train_steps`` updates of the world model on chunks
``[batch, length]`` of the sequence replay (each one compiled call, sampling included),
then one planning episode (one compiled ``lax.scan`` of the acting loop) stored whole. Every
``eval_every`` episodes one more episode runs without exploration noise (its return is
reported, its data not stored). Everything that changes is :class:`PlaNetState`, one pytree
value; the model's params are arguments of the compiled functions, so nothing recompiles after
the first episode. With ``action_repeat = k`` the agent runs on
:func:`mbrax.tasks.repeat.action_repeat` of the task (each action held for ``k`` control
steps); ``env_steps`` counts control steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.algos.planet_config import PlaNetConfig
from mbrax.data.sequence import SequenceBuffer, add_transitions, can_sample, sample_chunks
from mbrax.models.base import single
from mbrax.models.latent import (
    LatentDynamics,
    WorldModel,
    make_update,
    optimizer_init,
    world_model_init,
    world_model_optimizer,
)
from mbrax.models.latent.replay import (
    LatentActing,
    acting_init,
    agent_task,
    filtered,
    grow_replay,
    replay_for,
)
from mbrax.planners.config import build_planner
from mbrax.rollout import model_objective
from mbrax.tasks.base import Task
from mbrax.types import Array, PRNGKey


class PlaNetState(NamedTuple):
    """Everything a PlaNet run carries from one episode to the next (checkpointed by key
    path)."""

    wm: WorldModel
    opt: optax.OptState
    buffer: SequenceBuffer  # the real episodes, observations as the agent sees them
    key: PRNGKey
    episode: Array  # int32 []: episodes stored
    updates: Array  # int32 []: world-model gradient steps done


class PlaNet:
    """A PlaNet run on one pure-JAX task. Methods are the loop's steps; the state is
    ``self.state`` (a :class:`PlaNetState`), :meth:`iterate` the loop as a function of it."""

    def __init__(self, task: Task, cfg: PlaNetConfig | None = None, *, seed: int = 0):
        cfg = PlaNetConfig() if cfg is None else cfg
        task, self.rssm, self.pixels = agent_task(task, cfg, "PlaNet")
        self.task, self.cfg, self.spec = task, cfg, task.spec
        self.model = LatentDynamics(self.rssm)
        self.planner = build_planner(cfg.planner, self.spec)
        self.tx = world_model_optimizer(cfg.lr, cfg.grad_clip)
        key, k_model = jax.random.split(jax.random.PRNGKey(seed))
        wm = world_model_init(k_model, self.rssm)
        self.state = PlaNetState(
            wm=wm,
            opt=optimizer_init(self.tx, wm),
            buffer=replay_for(task, cfg.episodes),
            key=key,
            episode=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
        )
        self._compiled: dict[str, Callable] = {}
        self.update = make_update(self.tx)
        self.train_step = jax.jit(self._train_step)

    def with_capacity(self, state: PlaNetState, episodes: int) -> PlaNetState:
        """``state`` with its replay made room for ``episodes`` episodes (the stored steps
        copied, as many as fit)."""
        return state._replace(buffer=grow_replay(state.buffer, replay_for(self.task, episodes)))

    # -- the world model ----------------------------------------------------------------------

    def _train_step(self, wm, opt, buffer, key):
        k_chunk, k_loss = jax.random.split(key)
        chunk = sample_chunks(buffer, k_chunk, self.cfg.batch, self.cfg.length)
        return self.update(wm, opt, chunk, k_loss)

    def train(self) -> dict:
        """``train_steps`` updates, each one compiled call (sampling included); the metrics are
        their means (``nelbo_first``: the first update's). A Python loop, not a ``lax.scan``:
        XLA's CPU convolutions inside a loop body ran about 16 times slower than in a call of
        their own (3 updates of the pixel model: 51.7 s against 3.2 s)."""
        s = self.state
        k, key = jax.random.split(s.key)
        wm, opt, ms = s.wm, s.opt, []
        for kk in jax.random.split(k, self.cfg.train_steps):
            wm, opt, m = self.train_step(wm, opt, s.buffer, kk)
            ms.append(m)
        self.state = s._replace(wm=wm, opt=opt, key=key, updates=s.updates + self.cfg.train_steps)
        ms = jax.device_get(ms)
        out = {name: float(np.mean([m[name] for m in ms])) for name in ms[0]}
        return out | {"nelbo_first": float(ms[0]["nelbo"])}

    # -- acting -------------------------------------------------------------------------------

    def objective(self, wm: WorldModel, s: Array):
        """The planner's objective at the model state ``s[D]``: the learned reward along the
        prior's imagined states."""
        return model_objective(self.model, single(wm), s, reward_fn=None,
                               method=self.cfg.propagation, particles=1)  # fmt: skip

    def actor(self, wm: WorldModel, noise: float) -> acting.Actor:
        """The planning agent: filter the model state on each observation, plan from it, act
        with Gaussian noise of std ``noise``. Its state is ``(LatentActing, planner state)``;
        its extras the planner's predicted return of the executed plan."""
        planner, cfg = self.planner, self.rssm
        low, high = jnp.asarray(self.spec.act_low), jnp.asarray(self.spec.act_high)

        def init(key, obs):
            return acting_init(cfg), planner.init()

        def act(astate, key, obs, task_state):
            st, pstate = astate
            s = filtered(wm, st, obs)
            k_plan, k_noise = jax.random.split(key)
            seq, pstate, info = planner.plan(pstate, k_plan, s, self.objective(wm, s))
            a = seq[0] + noise * jax.random.normal(k_noise, seq[0].shape, seq[0].dtype)
            a = jnp.clip(a, low, high)
            return a, (LatentActing(s, a, jnp.zeros((), bool)), pstate), info.plan_return

        return acting.Actor(init, act)

    def episode_fn(self, kind: str) -> Callable:
        """A compiled ``(wm, key, episode_id) -> Episode``: ``kind`` random (uniform actions),
        explore (planning with noise) or eval (planning without)."""
        if kind not in self._compiled:
            spec = self.spec
            if kind == "random":
                rand = acting.uniform_actor(spec.act_low, spec.act_high)

                def act_random(st, k, o, ts):  # no plan: its predicted return is nan
                    return (*rand.act(st, k, o, ts)[:2], jnp.float32(jnp.nan))

                make = lambda wm: acting.actor(act_random)
            else:
                noise = self.cfg.action_noise if kind == "explore" else 0.0
                make = lambda wm: self.actor(wm, noise)

            @jax.jit
            def run(wm, key, episode_id):
                return acting.episode(self.task, make(wm), key, episode_id=episode_id)

            self._compiled[kind] = run
        return self._compiled[kind]

    def run_episode(self, kind: str):
        """One real episode under the current model: ``(Episode, seconds)``."""
        s = self.state
        k, key = jax.random.split(s.key)
        self.state = s._replace(key=key)
        t = time.perf_counter()
        ep = self.episode_fn(kind)(s.wm, k, s.episode)
        jax.block_until_ready(ep)
        return ep, time.perf_counter() - t

    def evaluate_episode(self, key: PRNGKey, episode_id: int = 0):
        """One episode of the current agent without exploration noise (an ``Episode``)."""
        return self.episode_fn("eval")(self.state.wm, key, episode_id)

    def store(self, ep) -> None:
        """Append an episode, whole, to the sequence replay."""
        s = self.state
        self.state = s._replace(buffer=add_transitions(s.buffer, ep.transitions, ep.valid),
                                episode=s.episode + 1)  # fmt: skip

    # -- the loop -----------------------------------------------------------------------------

    def iterate(self, state: PlaNetState) -> tuple[PlaNetState, dict]:
        """One episode of the loop as a function of the state: train, collect, store."""
        self.state = state
        cfg = self.cfg
        t0 = time.perf_counter()
        ep_i = int(state.episode)
        random_actions = ep_i < cfg.seed_episodes
        row = {"episode": ep_i + 1, "nelbo": float("nan"), "nelbo_first": float("nan"),
               "recon": float("nan"), "reward_loss": float("nan"), "kl": float("nan"),
               "train_s": 0.0}  # fmt: skip
        if not random_actions and can_sample(state.buffer, cfg.length):
            t = time.perf_counter()
            m = self.train()
            row |= {"nelbo": m["nelbo"], "nelbo_first": m["nelbo_first"], "recon": m["recon"],
                    "reward_loss": m["reward"], "kl": m["kl"],
                    "train_s": time.perf_counter() - t}  # fmt: skip
        ep, wall = self.run_episode("random" if random_actions else "explore")
        trs = ep.kept()
        if not self.pixels:
            acting.check_finite(trs, ep_i)
        steps = int(trs.reward.shape[0])
        predicted = np.asarray(ep.extras)[:steps]
        self.store(ep)
        transitions = int(self.state.buffer.size) - int(self.state.episode)
        row |= {"env_steps": transitions * cfg.action_repeat,
                "return": float(np.sum(trs.reward)),
                "predicted_return": float(np.nanmean(predicted)) if not random_actions
                else float("nan"),
                "plan_ms": float("nan") if random_actions else 1e3 * wall / max(steps, 1),
                "eval_return": float("nan"), "updates": int(self.state.updates)}  # fmt: skip
        if cfg.eval_every and not random_actions and (ep_i + 1) % cfg.eval_every == 0:
            ev, _ = self.run_episode("eval")
            row["eval_return"] = float(np.sum(ev.kept().reward))
        row["episode_s"] = time.perf_counter() - t0
        return self.state, row


__all__ = ["PlaNet", "PlaNetConfig", "PlaNetState"]
