"""MuZero (Schrittwieser et al., Nature 2020, "Mastering Atari, Go, chess and shogi by planning
with a learned model") on a pure-JAX task with discrete actions.

Three networks (Equinox MLPs, :class:`MuZeroNets`): the representation ``h(obs) -> s``, the
dynamics ``g(s, a) -> (s', r)`` (``a`` one-hot) and the prediction ``f(s) -> (policy logits,
value)``; latents are min-max normalised to ``[0, 1]``. Rewards are learned in units of ``u``,
the standard deviation of the rewards in the replay (their root mean square where they are
constant, as CartPole's; ``MuZeroState.unit``, set before every round of updates), values in
units of ``u / (1 - gamma)``: the targets are then of order 1
whatever the task's reward scale (the swing-up's reward moves by a few thousandths while the
pole hangs), so the value and reward losses are not drowned by the policy's. Every step of an
episode runs the tree search of :mod:`mbrax.algos.muzero_search` (``mctx``: Gumbel MuZero or
PUCT) through ``f`` at the root and ``g``, ``f`` inside, and acts with its action; the episode
is one compiled ``lax.scan`` (``acting.episode``) whose extras are the search's policy target and
root value.

The replay (:class:`EpisodeReplay`) holds whole real episodes: observations, action indices,
rewards, the search's policy targets and root values. An update samples ``batch`` states, and
from each unrolls ``g`` ``K = unroll`` steps along the actions taken; the loss is, at every
unrolled step ``k``, the cross-entropy of ``f``'s policy to the search's target, the squared
error of ``f``'s value to the n-step return ``sum_i gamma^i r_{t+k+i} + gamma^n v_{t+k+n}``
(``v`` the search's root value there, or the networks' own value with ``bootstrap='network'``;
0 after a termination), and for ``k >= 1`` the squared error of ``g``'s reward; past the end of
an episode an absorbing state (value and reward 0) after a termination, and nothing after the
time limit. The gradient into the dynamics is halved at every step (MuZero's). ``updates``
AdamW steps after every episode are one jitted ``lax.scan``.

With ``action_repeat = k`` the agent runs on :func:`mbrax.tasks.repeat.action_repeat` of the
task (each action held for ``k`` control steps: the replay, the model and the search step
``k`` at a time); ``env_steps`` counts control steps.

With ``eval_every`` (env steps) the loop also evaluates: after the episode that reaches or
passes each multiple of it, and after the run's last, ``eval_episodes`` episodes of the search
without exploration noise (:meth:`MuZero.evaluate`, ``explore`` 0) whose returns' mean and
standard deviation are the row's ``eval_return`` and ``eval_return_std``. They draw on keys of
their own (the same start states every time, from the seed, not the state's key), are not added
to the replay, and on a Python-stepped task run in an environment of their own (``eval_task``),
so a run trains the same with evaluation or without.

Everything that changes is :class:`MuZeroState`, one pytree value (checkpointed by key path);
the networks and keys are arguments of the compiled functions, so nothing recompiles.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import mctx
import numpy as np
import optax

from mbrax import acting
from mbrax.algos.muzero_config import MuZeroConfig
from mbrax.algos.muzero_replay import (
    EpisodeReplay,
    _replay_add,
    replay_add,
    replay_grow,
    replay_init,
    reward_unit,
)
from mbrax.algos.muzero_search import as_action, search
from mbrax.models.nn import MLP, mlp
from mbrax.tasks.base import Task
from mbrax.tasks.repeat import action_repeat
from mbrax.types import Array, PRNGKey, Transition


class MuZeroNets(eqx.Module):
    """The representation, dynamics and prediction networks."""

    represent: MLP  # obs[D] -> s[L]
    dynamics: MLP  # [s, one_hot(a)][L + N] -> [s', r][L + 1]
    predict: MLP  # s[L] -> [logits, value][N + 1]


def init_nets(key: PRNGKey, obs_dim: int, num_actions: int, cfg: MuZeroConfig) -> MuZeroNets:
    k1, k2, k3 = jax.random.split(key, 3)
    hid, lat = tuple(cfg.hidden), cfg.latent
    return MuZeroNets(mlp(k1, (obs_dim, *hid, lat), "elu"),
                      mlp(k2, (lat + num_actions, *hid, lat + 1), "elu"),
                      mlp(k3, (lat, *hid, num_actions + 1), "elu"))  # fmt: skip


def _minmax(s: Array) -> Array:
    lo, hi = jnp.min(s), jnp.max(s)
    return (s - lo) / jnp.maximum(hi - lo, 1e-5)


def represent(nets: MuZeroNets, obs: Array) -> Array:
    return _minmax(nets.represent(obs.astype(jnp.float32)))


def transition(nets: MuZeroNets, s: Array, a: Array) -> tuple[Array, Array]:
    """``(s', r)`` of the latent ``s[L]`` under the action index ``a`` (``r`` in units of
    ``unit``)."""
    n = nets.dynamics.layers[0].in_features - s.shape[-1]
    out = nets.dynamics(jnp.concatenate([s, jax.nn.one_hot(a, n)]))
    return _minmax(out[:-1]), out[-1]


def prediction(nets: MuZeroNets, s: Array) -> tuple[Array, Array]:
    """``(logits[N], value)``, the value in units of ``unit / (1 - gamma)``."""
    out = nets.predict(s)
    return out[:-1], out[-1]


class MuZeroState(NamedTuple):
    """Everything a MuZero run carries from one episode to the next."""

    nets: MuZeroNets
    opt: optax.OptState
    replay: EpisodeReplay
    key: PRNGKey
    episode: Array  # int32 []: episodes done
    env_steps: Array  # int32 []: real steps done
    updates: Array  # int32 []: gradient steps done
    unit: Array  # float32 []: the unit of rewards (values: unit / (1 - gamma))


def _scale_gradient(x: Array, scale: float) -> Array:
    return x * scale + jax.lax.stop_gradient(x) * (1.0 - scale)


class MuZero:
    """A MuZero run on one discrete-action task (pure-JAX, or Python-stepped such as a
    Gymnasium task); :meth:`iterate` is the loop."""

    def __init__(self, task, cfg: MuZeroConfig | None = None, *, seed: int = 0,
                 eval_task=None):  # fmt: skip
        """``eval_task``, on a Python-stepped task: a second instance of it for the evaluation
        episodes (default: the training one, between its episodes; each starts with a seeded
        reset)."""
        if task.spec.num_actions is None:
            raise ValueError(f"MuZero needs a discrete-action task; '{task.spec.name}' is "
                             "continuous (try cartpole-swingup-discrete)")  # fmt: skip
        cfg = MuZeroConfig() if cfg is None else cfg
        self.cfg = cfg
        if isinstance(task, Task):
            self.task, self.env = action_repeat(task, cfg.action_repeat), None
            self.spec = self.task.spec  # the repeated task's: episode_len in repeated steps
        else:  # a Python-stepped task (Gymnasium): the repeat is in the episode's loop
            self.task = self.env = task
            n_rep = -(-task.spec.episode_len // cfg.action_repeat)
            self.spec = task.spec._replace(episode_len=n_rep)
        self.eval_env = (eval_task or self.env) if self.env is not None else None
        self.n = task.spec.num_actions
        self.value_scale = 1.0 / (1.0 - cfg.discount)
        self.tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                              optax.adamw(cfg.lr, weight_decay=cfg.weight_decay))  # fmt: skip
        key, k_nets = jax.random.split(jax.random.PRNGKey(seed))
        self.eval_key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)  # apart from the state's
        nets = init_nets(k_nets, self.spec.obs_dim, self.n, cfg)
        self.state = MuZeroState(
            nets=nets, opt=self.tx.init(nets),
            replay=replay_init(cfg.episodes, self.spec.episode_len, self.spec.obs_dim, self.n),
            key=key, episode=jnp.zeros((), jnp.int32), env_steps=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32), unit=jnp.ones((), jnp.float32),
        )  # fmt: skip
        self._compiled: dict[str, Callable] = {}
        self.train = jax.jit(self._train)

    # -- the search over the learned model ----------------------------------------------------

    # The search runs in the units of the reward (``unit``): rewards as the network gives them,
    # values times 1 / (1 - gamma); its root value is turned back into the task's units.

    def root(self, nets: MuZeroNets, obs: Array) -> mctx.RootFnOutput:
        """The root of a search at ``obs[B, D]``."""
        s = jax.vmap(represent, (None, 0))(nets, obs)
        logits, v = jax.vmap(prediction, (None, 0))(nets, s)
        return mctx.RootFnOutput(prior_logits=logits, value=v * self.value_scale, embedding=s)

    def recurrent_fn(self, nets: MuZeroNets, key, action: Array, s: Array):
        """mctx's ``recurrent_fn`` over the learned model."""
        del key
        s2, r = jax.vmap(transition, (None, 0, 0))(nets, s, action)
        logits, v = jax.vmap(prediction, (None, 0))(nets, s2)
        disc = jnp.full(r.shape, self.cfg.discount, jnp.float32)
        out = mctx.RecurrentFnOutput(reward=r, discount=disc, prior_logits=logits,
                                     value=v * self.value_scale)  # fmt: skip
        return out, s2

    def plan(self, nets: MuZeroNets, unit: Array, key: PRNGKey, obs: Array, explore) -> tuple:
        """One search at ``obs[B, D]``: ``(action[B], policy target[B, N], root value[B])``,
        the root value in the task's units."""
        cfg = self.cfg
        a, policy, value = search(cfg.search, nets, key, self.root(nets, obs), self.recurrent_fn,
                                  simulations=cfg.simulations, explore=explore,
                                  max_depth=cfg.max_depth, q_scale=cfg.q_scale)  # fmt: skip
        return a, policy, value * unit

    def actor(self, nets: MuZeroNets, unit: Array, explore) -> acting.Actor:
        """The search as an actor; its extras are ``(policy target[N], root value)``."""

        def act(state, key, obs, task_state):
            a, policy, value = self.plan(nets, unit, key, obs[None], explore)
            return as_action(a[0]), state, (policy[0], value[0])

        return acting.actor(act)

    def episode_fn(self) -> Callable:
        """A compiled ``(nets, unit, key, episode_id, explore) -> Episode`` (on a Python-stepped
        task, :meth:`env_episode`)."""
        if self.env is not None:
            return lambda *args: self.env_episode(*args)[0]
        if "episode" not in self._compiled:

            @jax.jit
            def run(nets, unit, key, episode_id, explore):
                return acting.episode(self.task, self.actor(nets, unit, explore), key,
                                      episode_id=episode_id)  # fmt: skip

            self._compiled["episode"] = run
        return self._compiled["episode"]

    def env_episode(self, nets: MuZeroNets, unit: Array, key: PRNGKey, episode_id,
                    explore, env=None) -> tuple[acting.Episode, int]:  # fmt: skip
        """``(episode, env steps)``: one episode of a Python-stepped task (Gymnasium) with the
        search (one jitted call a step), each action held for ``action_repeat`` of the
        environment's steps (their rewards summed, cut short by a termination or the time
        limit), padded to the spec's length like a compiled episode: the steps after the last
        are invalid and repeat its final observation. ``x`` holds nothing (the environment's
        state is its own). ``env``: the environment to step (default the training one's)."""
        if "env_plan" not in self._compiled:
            one = lambda n, u, k, o, e: jax.tree.map(lambda a: a[0], self.plan(n, u, k, o[None], e))
            self._compiled["env_plan"] = jax.jit(one)
        plan, spec = self._compiled["env_plan"], self.spec
        env = self.env if env is None else env
        k_reset, key = jax.random.split(key)
        obs = env.reset(int(jax.random.randint(k_reset, (), 0, 2**31 - 1)))
        rows, extras, real_steps = [], [], 0
        for _ in range(spec.episode_len):
            key, k = jax.random.split(key)
            a, policy, value = plan(nets, unit, k, jnp.asarray(obs), explore)
            a, policy, value = jax.device_get((a, policy, value))  # one transfer per step
            action = np.asarray(a, np.float32).reshape(1)
            reward, term, trunc = 0.0, False, False
            for _ in range(self.cfg.action_repeat):
                obs2, r, term, trunc = env.step(action)
                reward, real_steps = reward + r, real_steps + 1
                if term or trunc:
                    break
            rows.append((obs, action, reward, obs2, term, trunc))
            extras.append((np.asarray(policy), float(value)))
            obs = obs2
            if term or trunc:
                break
        n, t_len = len(rows), spec.episode_len
        pad = [(obs, rows[-1][1], 0.0, obs, False, True)] * (t_len - n)
        trs = Transition(*(np.stack([np.asarray(r[i]) for r in rows + pad])
                                  for i in range(6)),
                                np.full((t_len,), int(episode_id), np.int32))  # fmt: skip
        trs = trs._replace(obs=trs.obs.astype(np.float32), reward=trs.reward.astype(np.float32),
                           next_obs=trs.next_obs.astype(np.float32))  # fmt: skip
        policy = np.stack([p for p, _ in extras] + [extras[-1][0]] * (t_len - n))
        value = np.asarray([v for _, v in extras] + [0.0] * (t_len - n), np.float32)
        ep = acting.Episode(trs, np.arange(t_len) < n, np.zeros((t_len + 1, 0), np.float32),
                            (policy, value))  # fmt: skip
        return ep, real_steps

    # -- learning -----------------------------------------------------------------------------

    def targets(self, nets: MuZeroNets, unit: Array, rep: EpisodeReplay, e: Array, t: Array):
        """The unroll's targets from step ``t`` of episode ``e``: actions[K], values[K + 1],
        policies[K + 1, N], rewards[K] (values and rewards in the units of ``unit``) and their
        masks."""
        cfg = self.cfg
        k_, n, g, T = cfg.unroll, cfg.td_steps, cfg.discount, rep.action.shape[1]
        length, term = rep.length[e], rep.terminal[e]
        j = t + jnp.arange(k_ + 1)
        i = j[:, None] + jnp.arange(n)[None]
        rew = jnp.where(i < length, rep.reward[e, jnp.clip(i, 0, T - 1)], 0.0)
        partial = jnp.sum(rew * g ** jnp.arange(n), axis=-1)
        m = jnp.clip(length - j, 0, n)
        b = j + m
        obs_b = rep.obs[e, jnp.clip(b, 0, T)]
        v_net = jax.vmap(lambda o: prediction(nets, represent(nets, o))[1])(obs_b)
        v_unit = unit * self.value_scale
        v_net = jax.lax.stop_gradient(v_net) * v_unit
        inside = v_net if cfg.bootstrap == "network" else rep.value[e, jnp.clip(b, 0, T - 1)]
        boot = jnp.where(b < length, inside, jnp.where(term, 0.0, v_net))
        z = (partial + g**m * boot) / v_unit
        v_mask = (j < length) | term
        policy = rep.policy[e, jnp.clip(j, 0, T - 1)]
        p_mask = j < length
        jr = j[1:] - 1
        r_target = jnp.where(jr < length, rep.reward[e, jnp.clip(jr, 0, T - 1)], 0.0)
        r_mask = (jr < length) | term
        actions = rep.action[e, jnp.clip(j[:-1], 0, T - 1)]
        return actions, z, v_mask, policy, p_mask, r_target / unit, r_mask

    def sample_loss(self, nets: MuZeroNets, obs: Array, targets) -> tuple[Array, Array]:
        """The unrolled loss of one sample: ``(total, [policy, value, reward])``."""
        actions, z, v_mask, policy, p_mask, r_target, r_mask = targets
        k_ = self.cfg.unroll
        acts = jnp.concatenate([actions, actions[-1:]])
        r_t = jnp.concatenate([jnp.zeros(1), r_target])
        r_m = jnp.concatenate([jnp.zeros(1, bool), r_mask])

        def step(carry, xs):
            s, r_pred = carry
            a, zk, vm, pk, pm, rt, rm = xs
            logits, v = prediction(nets, s)
            lp = -jnp.sum(pk * jax.nn.log_softmax(logits)) * pm
            lv = (v - zk) ** 2 * vm
            lr = (r_pred - rt) ** 2 * rm
            s2, r2 = transition(nets, s, a)
            return (_scale_gradient(s2, 0.5), r2), jnp.stack([lp, lv, lr])

        s0 = represent(nets, obs)
        xs = (acts, z, v_mask, policy, p_mask, r_t, r_m)
        _, parts = jax.lax.scan(step, (s0, jnp.zeros(())), xs)
        parts = jnp.sum(parts, axis=0) / (k_ + 1)
        total = parts[0] + self.cfg.value_weight * parts[1] + parts[2]
        return total, parts

    def loss(self, nets: MuZeroNets, unit: Array, rep: EpisodeReplay, key: PRNGKey):
        """The mean unrolled loss of ``batch`` states drawn from the replay."""
        cfg = self.cfg
        k_e, k_t = jax.random.split(key)
        stored = jnp.minimum(rep.count, rep.length.shape[0])
        e = jax.random.randint(k_e, (cfg.batch,), 0, jnp.maximum(stored, 1))
        t = jnp.floor(jax.random.uniform(k_t, (cfg.batch,)) * rep.length[e]).astype(jnp.int32)
        tg = jax.vmap(self.targets, (None, None, None, 0, 0))(nets, unit, rep, e, t)
        total, parts = jax.vmap(self.sample_loss, (None, 0, 0))(nets, rep.obs[e, t], tg)
        return jnp.mean(total), jnp.mean(parts, axis=0)

    def _train(self, nets: MuZeroNets, opt, rep: EpisodeReplay, key: PRNGKey):
        """``updates`` AdamW steps (one ``lax.scan``) in the replay's reward unit; returns the
        networks, the optimiser state, the unit and the last step's metrics."""
        unit = reward_unit(rep)

        def one(carry, k):
            nets, opt = carry
            grad_fn = jax.value_and_grad(self.loss, has_aux=True)
            (loss, parts), grads = grad_fn(nets, unit, rep, k)
            upd, opt = self.tx.update(grads, opt, nets)
            return (eqx.apply_updates(nets, upd), opt), jnp.concatenate([loss[None], parts])

        keys = jax.random.split(key, self.cfg.updates)
        (nets, opt), m = jax.lax.scan(one, (nets, opt), keys)
        return nets, opt, unit, m[-1]

    # -- the loop -----------------------------------------------------------------------------

    def evaluate(self, state: MuZeroState, key: PRNGKey, episodes: int,
                 explore: float = 0.0) -> np.ndarray:  # fmt: skip
        """The returns of ``episodes`` episodes of the search with the state's networks, greedy
        by default (``explore`` 0: no Gumbel or Dirichlet noise), on ``split(key, episodes)``;
        on a Python-stepped task one after another in ``eval_env``, else in one compiled call.
        Nothing of ``state`` changes."""
        keys = jax.random.split(key, episodes)
        explore = jnp.float32(explore)
        if self.env is not None:
            run = lambda k: self.env_episode(state.nets, state.unit, k, -1, explore,  # noqa: E731
                                             env=self.eval_env)[0].ret  # fmt: skip
            return np.asarray([float(run(k)) for k in keys], np.float64)
        if "eval" not in self._compiled:

            @jax.jit
            def run_all(nets, unit, keys, explore):
                one = lambda k: acting.episode(self.task, self.actor(nets, unit, explore), k,  # noqa: E731
                                               episode_id=-1).ret  # fmt: skip
                return jax.vmap(one)(keys)

            self._compiled["eval"] = run_all
        rets = self._compiled["eval"](state.nets, state.unit, keys, explore)
        return np.asarray(rets, np.float64)

    def eval_due(self, env_steps_before: int, env_steps: int, episode: int) -> bool:
        """Whether the loop evaluates after the episode ``episode`` (counted from 1) that took
        the env steps from ``env_steps_before`` to ``env_steps``."""
        every = self.cfg.eval_every
        if not every:
            return False
        return env_steps // every > env_steps_before // every or episode == self.cfg.episodes

    def iterate(self, state: MuZeroState) -> tuple[MuZeroState, dict]:
        """One episode of the loop: collect with the search, add it, then the updates (and the
        evaluation, when due)."""
        t0 = time.perf_counter()
        key, k_ep, k_train = jax.random.split(state.key, 3)
        args = (state.nets, state.unit, k_ep, state.episode, jnp.float32(self.cfg.explore))
        if self.env is None:
            ep = self.episode_fn()(*args)
            real = int(jnp.sum(ep.valid)) * self.cfg.action_repeat
        else:
            ep, real = self.env_episode(*args)
        acting.check_finite(ep.kept(), int(state.episode))
        rep = _replay_add(state.replay, ep)
        steps = int(jnp.sum(ep.valid))
        collect_s = time.perf_counter() - t0
        row = {"episode": int(state.episode) + 1, "return": float(ep.ret),
               "root_value": float(jnp.mean(ep.extras[1][:steps])),
               "search_ms": 1e3 * collect_s / max(steps, 1), "loss": float("nan"),
               "policy_loss": float("nan"), "value_loss": float("nan"),
               "reward_loss": float("nan"), "train_s": 0.0}  # fmt: skip
        nets, opt, updates, unit = state.nets, state.opt, state.updates, state.unit
        if int(state.episode) + 1 >= self.cfg.warmup_episodes and self.cfg.updates:
            t = time.perf_counter()
            nets, opt, unit, m = self.train(nets, opt, rep, k_train)
            m = np.asarray(m)
            updates = updates + self.cfg.updates
            row |= {"loss": float(m[0]), "policy_loss": float(m[1]), "value_loss": float(m[2]),
                    "reward_loss": float(m[3]), "train_s": time.perf_counter() - t}  # fmt: skip
        before = int(state.env_steps)
        env_steps = state.env_steps + real
        state = MuZeroState(nets, opt, rep, key, state.episode + 1, env_steps, updates, unit)
        self.state = state
        row |= {"env_steps": int(state.env_steps), "updates": int(updates), "unit": float(unit),
                "episode_s": time.perf_counter() - t0}  # fmt: skip
        if self.cfg.eval_every:
            row |= {"eval_return": float("nan"), "eval_return_std": float("nan"), "eval_s": 0.0}
            if self.eval_due(before, int(state.env_steps), int(state.episode)):
                t = time.perf_counter()
                rets = self.evaluate(state, self.eval_key, self.cfg.eval_episodes)
                row |= {"eval_return": float(np.mean(rets)), "eval_return_std": float(np.std(rets)),
                        "eval_s": time.perf_counter() - t}  # fmt: skip
        return state, row

    def grow(self, state: MuZeroState, capacity: int) -> MuZeroState:
        """``state`` with its replay in a ring of ``capacity`` episodes."""
        return state._replace(replay=replay_grow(state.replay, capacity))


__all__ = ["EpisodeReplay", "MuZero", "MuZeroConfig", "MuZeroNets", "MuZeroState",
           "init_nets", "prediction", "replay_add", "replay_grow", "replay_init", "represent",
           "transition"]  # fmt: skip
