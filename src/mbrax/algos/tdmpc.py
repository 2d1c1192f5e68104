"""A TD-MPC2-style agent (Hansen, Su and Wang, ICLR 2024, "TD-MPC2: Scalable, Robust World
Models for Continuous Control") on a task observed as its state: a pure-JAX one (an episode
one compiled scan), or a Python-stepped one (Gymnasium, DeepMind Control: one compiled planning
call a step, :meth:`TDMPC.env_episode`).

The model is implicit, decoder-free: an encoder ``h(s) -> z`` whose output is SimNorm'd (a
softmax over each group of ``simnorm`` entries), latent dynamics ``d(z, a) -> z'`` (SimNorm'd
too), a reward head ``R(z, a)`` and an ensemble of ``num_q`` Q functions ``Q_i(z, a)``, both
discrete regressions onto two-hot targets over ``bins`` bins spaced evenly in symlog space
(``[vmin, vmax]``), and a policy prior ``pi(z)``, a tanh-squashed Gaussian. Every hidden layer
is linear, LayerNorm, Mish; the Q functions drop out after their first layer in training; the
last layers of the reward and Q heads start at zero. Actions are in ``[-1, 1]`` inside the
agent, scaled to the task's bounds outside.

The model loss (:meth:`TDMPC.world_loss`) over ``batch`` replayed subsequences of ``H``
transitions ``(s_0, a_0, r_0, ..., s_H)``: ``z_0 = h(s_0)``, ``z_(t+1) = d(z_t, a_t)``, and

    sum_t rho^t [ c ||z_(t+1) - sg(h(s_(t+1)))||^2 + r_c CE(R(z_t, a_t), r_t)
                  + v_c / num_q sum_i CE(Q_i(z_t, a_t), y_t) ] / H,
    y_t = r_t + gamma (1 - term_t) min_2 Qbar(z', pi(z')),

with ``z' = sg(h(s_(t+1)))``, ``min_2 Qbar`` the smaller of two target Q functions drawn from
the ensemble (the target ensemble an EMA of the Q functions, rate ``tau``). Adam, gradients
clipped, the encoder's learning rate scaled by ``enc_lr_scale``. The policy (:meth:`TDMPC.pi_loss`)
maximises ``sum_t rho^t (Q(z_t, pi(z_t)) / S + entropy_coef H[pi])`` on the rolled-out latents
(held fixed), ``Q`` the mean of two drawn Q functions, ``S`` a running (rate ``tau``) 5-95
percentile range of ``Q`` at ``t = 0``, each range floored at 1 before it enters the average.

Planning (:meth:`TDMPC.plan`) is TD-MPC2's MPPI in latent space: ``policy_trajs`` trajectories of
the policy rolled through ``d`` from ``z = h(s)`` join ``samples`` Gaussian sequences around the
mean (warm-started from the previous plan shifted one step, std ``max_std`` at the start of
every call) in each of ``iterations`` iterations; every sequence is scored by
``sum_(t<H) gamma^t R(z_t, a_t) + gamma^H Q(z_H, pi(z_H))`` (:meth:`TDMPC.trajectory_value`),
the ``elites`` best move the mean and std (weights ``exp(temperature (v - max v))``, std
clipped to ``[min_std, max_std]``), and the executed action is the first of one elite drawn by
those weights, plus ``std_0 N(0, 1)`` while exploring. The latent model has no termination head,
so a plan scores every sequence as if the episode went on to ``H`` and beyond (as TD-MPC2 does
outside its episodic variant); terminations enter only the TD targets, through ``term_t``.

The loop (:meth:`TDMPC.iterate`), one episode an iteration: episodes of uniformly random actions
until ``seed_steps`` env steps, then after each episode ``G T`` updates (``G =
updates_per_step``, ``T`` the episode length in agent steps, whether or not the episode
terminated before it) as one compiled ``lax.scan``, after the
seed episodes G times their agent steps, then one episode of the planner (one compiled
``lax.scan``, :func:`mbrax.acting.episode`). Everything that changes is :class:`TDMPCState`,
one pytree value (checkpointed by key path); the networks are arguments of the compiled
functions, so nothing recompiles after the first call of each.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbrax import acting
from mbrax.algos.tdmpc_config import PAPER, TDMPCConfig, discount_for
from mbrax.data.buffer import ReplayBuffer, buffer_add, buffer_grow, buffer_init, sequence_starts
from mbrax.models.latent.networks import symexp, symlog
from mbrax.tasks.base import Task
from mbrax.tasks.repeat import action_repeat
from mbrax.types import Array, PRNGKey, Transition

# -- networks -------------------------------------------------------------------------------


def simnorm(x: Array, group: int) -> Array:
    """SimNorm: a softmax over each consecutive group of ``group`` entries of the last axis."""
    g = x.reshape(*x.shape[:-1], x.shape[-1] // group, group)
    return jax.nn.softmax(g, axis=-1).reshape(x.shape)


def mish(x: Array) -> Array:
    return x * jnp.tanh(jax.nn.softplus(x))


class Net(eqx.Module):
    """Hidden layers of linear, LayerNorm, Mish, then a linear output (SimNorm'd after a
    LayerNorm when ``out_norm`` holds one); dropout after the first hidden layer's linear map
    when called with a key."""

    hidden: tuple[eqx.nn.Linear, ...]
    norms: tuple[eqx.nn.LayerNorm, ...]
    out: eqx.nn.Linear
    out_norm: tuple[eqx.nn.LayerNorm, ...]  # () or (LayerNorm,): then SimNorm
    simnorm: int = eqx.field(static=True)
    dropout: float = eqx.field(static=True)

    def __call__(self, x: Array, key: PRNGKey | None = None) -> Array:
        for i, (lin, ln) in enumerate(zip(self.hidden, self.norms, strict=True)):
            x = lin(x)
            if i == 0 and self.dropout > 0 and key is not None:
                keep = jax.random.bernoulli(key, 1.0 - self.dropout, x.shape)
                x = jnp.where(keep, x / (1.0 - self.dropout), 0.0)
            x = mish(ln(x))
        x = self.out(x)
        if self.out_norm:
            x = simnorm(self.out_norm[0](x), self.simnorm)
        return x


def make_net(key: PRNGKey, sizes, *, simnorm_group: int = 0, dropout: float = 0.0,
             zero_out: bool = False) -> Net:  # fmt: skip
    """A :class:`Net` of layer sizes ``sizes`` (input first, output last)."""
    keys = jax.random.split(key, len(sizes) - 1)
    lin = [eqx.nn.Linear(i, o, key=k, dtype=jnp.float32)
           for k, i, o in zip(keys, sizes[:-1], sizes[1:], strict=True)]  # fmt: skip
    out = lin[-1]
    if zero_out:
        out = eqx.tree_at(lambda m: (m.weight, m.bias), out,
                          (jnp.zeros_like(out.weight), jnp.zeros_like(out.bias)))  # fmt: skip
    norms = tuple(eqx.nn.LayerNorm(o) for o in sizes[1:-1])
    out_norm = (eqx.nn.LayerNorm(sizes[-1]),) if simnorm_group else ()
    return Net(tuple(lin[:-1]), norms, out, out_norm, simnorm_group, float(dropout))


class WorldNets(eqx.Module):
    """The model: encoder, latent dynamics, reward head and the Q ensemble (a member axis on
    every leaf of ``qs``)."""

    encoder: Net  # s[D] -> z[L]
    dynamics: Net  # [z, a][L + A] -> z'[L]
    reward: Net  # [z, a] -> logits[bins]
    qs: Net  # [z, a] -> logits[bins], member axis [num_q]


def init_nets(key: PRNGKey, obs_dim: int, act_dim: int, cfg: TDMPCConfig):
    """``(world, pi)``: the model and the policy prior (``z -> [mu[A], log_std[A]]``)."""
    k_e, k_d, k_r, k_q, k_p = jax.random.split(key, 5)
    L, h = cfg.latent, cfg.hidden
    enc = make_net(k_e, (obs_dim, cfg.enc_hidden, L), simnorm_group=cfg.simnorm)
    dyn = make_net(k_d, (L + act_dim, h, h, L), simnorm_group=cfg.simnorm)
    rew = make_net(k_r, (L + act_dim, h, h, cfg.bins), zero_out=True)
    qs = eqx.filter_vmap(lambda k: make_net(k, (L + act_dim, h, h, cfg.bins),
                                            dropout=cfg.q_dropout, zero_out=True))(
        jax.random.split(k_q, cfg.num_q))  # fmt: skip
    pi = make_net(k_p, (L, h, h, 2 * act_dim))
    return WorldNets(enc, dyn, rew, qs), pi


# -- two-hot regression -----------------------------------------------------------------------


class Bins(NamedTuple):
    vmin: float
    vmax: float
    n: int

    @property
    def centres(self) -> Array:
        return jnp.linspace(self.vmin, self.vmax, self.n)

    def two_hot(self, y: Array) -> Array:
        """``[..., n]``: the weights on the two bins around ``symlog(y)`` that average to it."""
        delta = (self.vmax - self.vmin) / (self.n - 1)
        pos = (jnp.clip(symlog(y), self.vmin, self.vmax) - self.vmin) / delta
        i = jnp.clip(jnp.floor(pos), 0, self.n - 2)
        w = (pos - i)[..., None]
        i = i.astype(jnp.int32)
        return jax.nn.one_hot(i, self.n) * (1.0 - w) + jax.nn.one_hot(i + 1, self.n) * w

    def value(self, logits: Array) -> Array:
        """The distribution's mean in symlog space, mapped back."""
        return symexp(jnp.sum(jax.nn.softmax(logits, axis=-1) * self.centres, axis=-1))

    def ce(self, logits: Array, y: Array) -> Array:
        return -jnp.sum(self.two_hot(y) * jax.nn.log_softmax(logits, axis=-1), axis=-1)


# -- the agent's state ------------------------------------------------------------------------


class TDMPCState(NamedTuple):
    """Everything a TD-MPC2-style run carries from one episode to the next."""

    world: WorldNets
    pi: Net
    target_qs: Net  # the EMA of world.qs
    world_opt: optax.OptState
    pi_opt: optax.OptState
    scale: Array  # float32 []: the running 5-95 percentile range of Q
    buffer: ReplayBuffer
    key: PRNGKey
    episode: Array  # int32 []: episodes done
    env_steps: Array  # int32 []: control steps done
    updates: Array  # int32 []: updates done


def capacity_episodes(episodes: int) -> int:
    """The replay's room in episodes for a run of ``episodes``: a power of two, at least 16."""
    return max(16, 1 << max(int(episodes) - 1, 0).bit_length())


LOSSES = ("loss", "consistency", "reward_loss", "value_loss", "pi_loss", "pi_entropy", "q_scale",
          "grad_norm")  # fmt: skip


class TDMPC:
    """A TD-MPC2-style run on one continuous-action task (pure-JAX, or Python-stepped);
    :meth:`iterate` is the loop, ``self.state`` the state between iterations."""

    def __init__(self, task, cfg: TDMPCConfig | None = None, *, seed: int = 0):
        if task.spec.num_actions is not None:
            raise ValueError(f"the TD-MPC agent needs continuous actions; '{task.spec.name}' has "
                             f"{task.spec.num_actions} discrete ones")  # fmt: skip
        cfg = TDMPCConfig() if cfg is None else cfg
        self.cfg = cfg
        if task.spec.episode_len % cfg.action_repeat:
            raise ValueError(f"action repeat {cfg.action_repeat} does not divide the episode's "
                             f"{task.spec.episode_len} steps of '{task.spec.name}'")  # fmt: skip
        if isinstance(task, Task):
            self.task, self.env = action_repeat(task, cfg.action_repeat), None
            self.spec = self.task.spec  # episode_len in agent steps
        else:  # a Python-stepped task (Gymnasium, DeepMind Control): the repeat in the loop
            self.task = self.env = task
            n_rep = -(-task.spec.episode_len // cfg.action_repeat)
            self.spec = task.spec._replace(episode_len=n_rep)
        self.T = self.spec.episode_len
        self.A = self.spec.act_dim
        self.seed_episodes = math.ceil(cfg.seed_steps / (self.T * cfg.action_repeat))
        if self.seed_episodes >= cfg.episodes:
            raise ValueError(f"seed_steps ({cfg.seed_steps}) take {self.seed_episodes} episodes, "
                             f"leaving none of the {cfg.episodes} to plan")  # fmt: skip
        self.gamma = discount_for(cfg, self.T)
        self.bins = Bins(cfg.vmin, cfg.vmax, cfg.bins)
        low = jnp.asarray(self.spec.act_low, jnp.float32)
        high = jnp.asarray(self.spec.act_high, jnp.float32)
        self.mid, self.half = 0.5 * (high + low), 0.5 * (high - low)
        self.world_tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.lr))
        self.pi_tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip),
                                 optax.adam(cfg.lr, eps=1e-5))  # fmt: skip
        key, k_nets = jax.random.split(jax.random.PRNGKey(seed))
        world, pi = init_nets(k_nets, self.spec.obs_dim, self.A, cfg)
        self.state = TDMPCState(
            world=world, pi=pi, target_qs=world.qs, world_opt=self.world_tx.init(world),
            pi_opt=self.pi_tx.init(pi), scale=jnp.ones((), jnp.float32),
            buffer=self.replay_for(cfg.episodes), key=key,
            episode=jnp.zeros((), jnp.int32), env_steps=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
        )  # fmt: skip
        self._compiled: dict[str, Callable] = {}
        self.train_fn = jax.jit(self._train)

    def replay_for(self, episodes: int) -> ReplayBuffer:
        """An empty replay with room for ``episodes`` episodes, rounded up to a power of two of
        at least 16 (:func:`capacity_episodes`), so that runs of nearby lengths, and a run
        extended within its bucket, share the compiled updates."""
        return buffer_init(capacity_episodes(episodes) * self.T, self.spec.obs_dim, self.A)

    def with_capacity(self, state: TDMPCState, episodes: int) -> TDMPCState:
        """``state`` with its replay made room for ``episodes`` episodes."""
        need = capacity_episodes(episodes) * self.T
        if need <= state.buffer.capacity:
            return state
        return state._replace(buffer=buffer_grow(state.buffer, need))

    # -- the networks on batches ---------------------------------------------------------------

    def encode(self, world: WorldNets, obs: Array) -> Array:
        """``z[..., L]`` of ``obs[..., D]``."""
        f = world.encoder
        for _ in range(obs.ndim - 1):
            f = jax.vmap(f)
        return f(obs.astype(jnp.float32))

    @staticmethod
    def _za(net, z: Array, a: Array) -> Array:
        f = net
        for _ in range(z.ndim - 1):
            f = jax.vmap(f)
        return f(jnp.concatenate([z, a], axis=-1))

    def next(self, world: WorldNets, z: Array, a: Array) -> Array:
        return self._za(world.dynamics, z, a)

    def reward(self, world: WorldNets, z: Array, a: Array) -> Array:
        """The predicted reward (the two-hot head's mean)."""
        return self.bins.value(self._za(world.reward, z, a))

    def q_logits(self, qs: Net, z: Array, a: Array, key: PRNGKey | None = None) -> Array:
        """``[num_q, ..., bins]``: every Q function's logits at ``(z[..., L], a[..., A])``;
        with a key, each drops out on its own."""
        za = jnp.concatenate([z, a], axis=-1)
        lead = za.shape[:-1]
        flat = za.reshape(-1, za.shape[-1])
        n = jax.tree.leaves(qs)[0].shape[0]
        if key is None:
            out = eqx.filter_vmap(lambda q: jax.vmap(q)(flat))(qs)
        else:
            keys = jax.random.split(key, (n, flat.shape[0]))
            out = eqx.filter_vmap(lambda q, k: jax.vmap(q)(flat, k))(qs, keys)
        return out.reshape(n, *lead, out.shape[-1])

    def q_value(self, qs: Net, z: Array, a: Array, key: PRNGKey, kind: str = "avg") -> Array:
        """The mean (``avg``) or the smaller (``min``) of two Q functions drawn from the
        ensemble, at ``(z[..., L], a[..., A])``."""
        idx = jax.random.choice(key, self.cfg.num_q, (2,), replace=False)
        two = jax.tree.map(lambda x: x[idx], qs)  # only the two drawn ones are evaluated
        v = self.bins.value(self.q_logits(two, z, a))
        return jnp.mean(v, axis=0) if kind == "avg" else jnp.min(v, axis=0)

    def pi_dist(self, pi: Net, z: Array) -> tuple[Array, Array]:
        """``(mu, log_std)`` of the pre-tanh Gaussian at ``z[..., L]``."""
        f = pi
        for _ in range(z.ndim - 1):
            f = jax.vmap(f)
        out = f(z)
        mu, raw = out[..., : self.A], out[..., self.A :]
        lo, hi = self.cfg.log_std_min, self.cfg.log_std_max
        return mu, lo + 0.5 * (hi - lo) * (jnp.tanh(raw) + 1.0)

    def pi_sample(self, pi: Net, z: Array, key: PRNGKey) -> tuple[Array, Array]:
        """``(action[..., A], log_prob[...])``: a reparameterised draw of the squashed Gaussian
        (in ``[-1, 1]``) and its log density."""
        mu, log_std = self.pi_dist(pi, z)
        eps = jax.random.normal(key, mu.shape, mu.dtype)
        u = mu + jnp.exp(log_std) * eps
        a = jnp.tanh(u)
        log_prob = jnp.sum(-0.5 * eps**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)
        log_prob = log_prob - jnp.sum(jnp.log(jnp.maximum(1.0 - a**2, 0.0) + 1e-6), axis=-1)
        return a, log_prob

    # -- planning ------------------------------------------------------------------------------

    def trajectory_value(self, world: WorldNets, pi: Net, z: Array, actions: Array,
                         key: PRNGKey) -> Array:  # fmt: skip
        """``[N]``: ``sum_(t<H) gamma^t R(z_t, a_t) + gamma^H Q(z_H, pi(z_H))`` of every
        sequence ``actions[N, H, A]`` from ``z[L]`` through the latent dynamics."""
        n = actions.shape[0]

        def step(carry, a):
            zz, ret, disc = carry
            ret = ret + disc * self.reward(world, zz, a)
            return (self.next(world, zz, a), ret, disc * self.gamma), None

        carry = (jnp.broadcast_to(z, (n, z.shape[-1])), jnp.zeros(n), jnp.ones(()))
        (z_h, ret, disc), _ = jax.lax.scan(step, carry, jnp.swapaxes(actions, 0, 1))
        k_pi, k_q = jax.random.split(key)
        a_h, _ = self.pi_sample(pi, z_h, k_pi)
        return ret + disc * self.q_value(world.qs, z_h, a_h, k_q, "avg")

    def policy_rollout(self, world: WorldNets, pi: Net, z: Array, key: PRNGKey, n: int) -> Array:
        """``[n, H, A]``: the policy's draws along ``n`` latent rollouts from ``z[L]``."""

        def step(zz, k):
            a, _ = self.pi_sample(pi, zz, k)
            return self.next(world, zz, a), a

        zs = jnp.broadcast_to(z, (n, z.shape[-1]))
        _, acts = jax.lax.scan(step, zs, jax.random.split(key, self.cfg.horizon))
        return jnp.swapaxes(acts, 0, 1)

    def plan(self, world: WorldNets, pi: Net, key: PRNGKey, obs: Array, mean: Array,
             explore: Array) -> tuple[Array, Array, dict]:  # fmt: skip
        """One MPPI call at ``obs``: ``(action[A] in [-1, 1], the next warm start[H, A], info)``
        with ``mean`` the warm start; ``explore`` (0 or 1) scales the exploration noise. The
        info holds the executed elite sequence ``plan[H, A]``, its ``value`` and the first
        step's ``std``."""
        cfg = self.cfg
        H, A, N, P, K = cfg.horizon, self.A, cfg.samples, cfg.policy_trajs, cfg.elites
        k_pi, k_it, k_sel, k_ex = jax.random.split(key, 4)
        z = self.encode(world, obs)
        pi_actions = (self.policy_rollout(world, pi, z, k_pi, P) if P
                      else jnp.zeros((0, H, A), jnp.float32))  # fmt: skip

        def iteration(carry, k):
            mean, std, _, _, _ = carry
            k_n, k_v = jax.random.split(k)
            noise = jax.random.normal(k_n, (N, H, A), jnp.float32)
            samples = jnp.clip(mean + std * noise, -1.0, 1.0)
            acts = jnp.concatenate([pi_actions, samples], axis=0)
            values = jnp.nan_to_num(self.trajectory_value(world, pi, z, acts, k_v), nan=0.0)
            e_val, e_idx = jax.lax.top_k(values, K)
            e_act = acts[e_idx]
            score = jnp.exp(cfg.temperature * (e_val - jnp.max(e_val)))
            score = score / jnp.sum(score)
            mean = jnp.einsum("k,kha->ha", score, e_act)
            var = jnp.einsum("k,kha->ha", score, (e_act - mean) ** 2)
            std = jnp.clip(jnp.sqrt(var), cfg.min_std, cfg.max_std)
            return (mean, std, e_act, e_val, score), None

        init = (jnp.asarray(mean, jnp.float32), jnp.full((H, A), cfg.max_std, jnp.float32),
                jnp.zeros((K, H, A)), jnp.zeros(K), jnp.full(K, 1.0 / K))  # fmt: skip
        (mean, std, e_act, e_val, score), _ = jax.lax.scan(
            iteration, init, jax.random.split(k_it, cfg.iterations)
        )
        i = jax.random.categorical(k_sel, jnp.log(score))
        seq = e_act[i]
        a = seq[0] + explore * std[0] * jax.random.normal(k_ex, (A,), jnp.float32)
        warm = jnp.concatenate([mean[1:], jnp.zeros((1, A))], axis=0)
        return jnp.clip(a, -1.0, 1.0), warm, {"plan": seq, "value": e_val[i], "std": std[0]}

    def actor(self, world: WorldNets, pi: Net, explore) -> acting.Actor:
        """The planner as an actor; its state is the warm start, its extras the plan's value."""
        cfg = self.cfg

        def init(key, obs):
            return jnp.zeros((cfg.horizon, self.A), jnp.float32)

        def act(mean, key, obs, task_state):
            a, warm, info = self.plan(world, pi, key, obs, mean, explore)
            return self.mid + self.half * a, warm, info["value"]

        return acting.Actor(init, act)

    def episode_fn(self, kind: str) -> Callable:
        """A compiled episode: ``random`` ``(key, episode_id) -> Episode``; ``plan``
        ``(world, pi, key, episode_id, explore) -> Episode``; ``eval`` ``(world, pi, keys[E])
        -> returns[E]`` (the planner without exploration noise)."""
        if kind not in self._compiled:
            task = self.task
            if kind == "random":
                uni = acting.uniform_actor(self.spec.act_low, self.spec.act_high)
                fn = jax.jit(lambda key, eid: acting.episode(task, uni, key, episode_id=eid))
            elif kind == "plan":

                @jax.jit
                def fn(world, pi, key, eid, explore):
                    return acting.episode(task, self.actor(world, pi, explore), key,
                                          episode_id=eid)  # fmt: skip
            else:

                @jax.jit
                def fn(world, pi, keys):
                    one = lambda k: acting.episode(task, self.actor(world, pi, 0.0), k,
                                                   episode_id=-1).ret  # fmt: skip
                    return jax.vmap(one)(keys)

            self._compiled[kind] = fn
        return self._compiled[kind]

    def env_episode(self, world: WorldNets, pi: Net, key: PRNGKey, episode_id: int,
                    explore: float, random: bool = False):  # fmt: skip
        """One episode of a Python-stepped task: ``(transitions (numpy), the plans' values,
        env steps)``, the planner (one jitted call a step, its warm start carried) or uniform
        actions (``random``), each action held for ``action_repeat`` of the environment's steps
        (their rewards summed, cut short by a termination or the time limit)."""
        if "env_plan" not in self._compiled:

            def one(world, pi, key, obs, mean, explore):
                a, warm, info = self.plan(world, pi, key, obs, mean, explore)
                return self.mid + self.half * a, warm, info["value"]

            self._compiled["env_plan"] = jax.jit(one)
        plan, env, spec = self._compiled["env_plan"], self.env, self.spec
        k_reset, k_rand, key = jax.random.split(key, 3)
        rng = np.random.default_rng(int(jax.random.randint(k_rand, (), 0, 2**31 - 1)))
        low, high = np.asarray(spec.act_low, np.float32), np.asarray(spec.act_high, np.float32)
        obs = np.asarray(env.reset(int(jax.random.randint(k_reset, (), 0, 2**31 - 1))),
                         np.float32)  # fmt: skip
        mean = jnp.zeros((self.cfg.horizon, self.A), jnp.float32)
        rows, values, real = [], [], 0
        explore = jnp.float32(explore)
        for _ in range(spec.episode_len):
            key, k = jax.random.split(key)
            if random:
                action, value = rng.uniform(low, high).astype(np.float32), np.nan
            else:
                a, mean, value = plan(world, pi, k, jnp.asarray(obs), mean, explore)
                a, value = jax.device_get((a, value))  # one transfer for the step's results
                action, value = np.asarray(a, np.float32), float(value)
            reward, term, trunc = 0.0, False, False
            for _ in range(self.cfg.action_repeat):
                obs2, r, term, trunc = env.step(action)
                reward, real = reward + float(r), real + 1
                if term or trunc:
                    break
            obs2 = np.asarray(obs2, np.float32)
            rows.append((obs, action, reward, obs2, bool(term), bool(trunc)))
            values.append(value)
            obs = obs2
            if term or trunc:
                break
        col = lambda i, dtype: np.asarray([r[i] for r in rows], dtype)  # noqa: E731
        n = len(rows)
        trs = Transition(col(0, np.float32).reshape(n, -1), col(1, np.float32).reshape(n, -1),
                         col(2, np.float32), col(3, np.float32).reshape(n, -1), col(4, bool),
                         col(5, bool) | (np.arange(n) == n - 1),
                         np.full((n,), int(episode_id), np.int32))  # fmt: skip
        return trs, np.asarray(values, np.float32), real

    # -- learning ------------------------------------------------------------------------------

    def world_loss(self, world: WorldNets, pi: Net, target_qs: Net, batch: Transition,
                   key: PRNGKey):  # fmt: skip
        """The model loss of ``batch`` (fields ``[B, H, ...]``, actions in ``[-1, 1]``):
        ``(loss, (latents[H + 1, B, L], consistency, reward loss, value loss))``."""
        cfg = self.cfg
        H = cfg.horizon
        k_pi, k_q, k_drop = jax.random.split(key, 3)
        act = jnp.swapaxes(batch.action, 0, 1)  # [H, B, A]
        rew = jnp.swapaxes(batch.reward, 0, 1)
        term = jnp.swapaxes(batch.terminated, 0, 1).astype(jnp.float32)
        next_z = jax.lax.stop_gradient(self.encode(world, jnp.swapaxes(batch.next_obs, 0, 1)))
        a2, _ = self.pi_sample(pi, next_z, k_pi)
        q2 = self.q_value(target_qs, next_z, a2, k_q, "min")
        td = jax.lax.stop_gradient(rew + self.gamma * (1.0 - term) * q2)  # [H, B]
        z0 = self.encode(world, batch.obs[:, 0])

        def step(z, a):
            z2 = self.next(world, z, a)
            return z2, z2

        _, pred = jax.lax.scan(step, z0, act)  # [H, B, L]
        w = cfg.rho ** jnp.arange(H, dtype=jnp.float32)
        consistency = jnp.sum(w * jnp.mean((pred - next_z) ** 2, axis=(1, 2)))
        zs = jnp.concatenate([z0[None], pred], axis=0)
        r_logits = self._za(world.reward, zs[:-1], act)
        reward_loss = jnp.sum(w * jnp.mean(self.bins.ce(r_logits, rew), axis=1))
        q_logits = self.q_logits(world.qs, zs[:-1], act, k_drop)  # [num_q, H, B, bins]
        value_loss = jnp.sum(w * jnp.mean(self.bins.ce(q_logits, td[None]), axis=(0, 2)))
        consistency, reward_loss, value_loss = (x / H for x in (consistency, reward_loss,
                                                                value_loss))  # fmt: skip
        loss = (cfg.consistency_coef * consistency + cfg.reward_coef * reward_loss
                + cfg.value_coef * value_loss)  # fmt: skip
        return loss, (zs, consistency, reward_loss, value_loss)

    def pi_loss(self, pi: Net, world: WorldNets, zs: Array, scale: Array, key: PRNGKey):
        """The policy's loss on the latents ``zs[H + 1, B, L]`` (held fixed): ``(loss, (new
        scale, entropy))``."""
        cfg = self.cfg
        k_a, k_q = jax.random.split(key)
        zs = jax.lax.stop_gradient(zs)
        a, log_prob = self.pi_sample(pi, zs, k_a)
        q = self.q_value(world.qs, zs, a, k_q, "avg")  # [H + 1, B]
        q0 = jax.lax.stop_gradient(q[0])
        spread = jnp.percentile(q0, 95.0) - jnp.percentile(q0, 5.0)
        # floored at 1 before the running average (as TD-MPC2 does), so the scale, which starts
        # at 1, never falls below it and a flat Q early on cannot inflate the policy's gradient
        scale = (1.0 - cfg.tau) * scale + cfg.tau * jnp.maximum(spread, 1.0)
        w = cfg.rho ** jnp.arange(zs.shape[0], dtype=jnp.float32)
        per_t = -jnp.mean(cfg.entropy_coef * -log_prob + q / scale, axis=1)
        return jnp.mean(w * per_t), (scale, -jnp.mean(log_prob))

    def update(self, state: TDMPCState, batch: Transition, key: PRNGKey):
        """One update of the model, then the policy, then the target Q functions:
        ``(world, pi, target_qs, world_opt, pi_opt, scale, metrics[len(LOSSES)])``."""
        cfg = self.cfg
        k_w, k_p = jax.random.split(key)
        batch = batch._replace(action=(batch.action - self.mid) / self.half)
        grad_fn = jax.value_and_grad(self.world_loss, has_aux=True)
        (loss, (zs, cons, rl, vl)), grads = grad_fn(state.world, state.pi, state.target_qs,
                                                    batch, k_w)  # fmt: skip
        gnorm = optax.tree.norm(grads)
        upd, world_opt = self.world_tx.update(grads, state.world_opt, state.world)
        upd = eqx.tree_at(lambda w: w.encoder, upd,
                          jax.tree.map(lambda u: u * cfg.enc_lr_scale, upd.encoder))  # fmt: skip
        world = eqx.apply_updates(state.world, upd)
        p_fn = jax.value_and_grad(self.pi_loss, has_aux=True)
        (pl, (scale, ent)), p_grads = p_fn(state.pi, world, zs, state.scale, k_p)
        p_upd, pi_opt = self.pi_tx.update(p_grads, state.pi_opt, state.pi)
        pi = eqx.apply_updates(state.pi, p_upd)
        target_qs = jax.tree.map(lambda t, q: t + cfg.tau * (q - t), state.target_qs, world.qs)
        metrics = jnp.stack([loss, cons, rl, vl, pl, ent, scale, gnorm])
        return world, pi, target_qs, world_opt, pi_opt, scale, metrics

    def _train(self, state: TDMPCState, key: PRNGKey) -> tuple[TDMPCState, Array]:
        """``G T`` updates (one ``lax.scan``) on subsequences of the replay; returns the state
        and the updates' mean metrics."""
        cfg, H = self.cfg, self.cfg.horizon
        buf = state.buffer
        cum = jnp.cumsum(sequence_starts(buf, H).astype(jnp.int32))
        c = buf.capacity

        def sample(k):
            u = jax.random.randint(k, (cfg.batch,), 0, jnp.maximum(cum[-1], 1))
            s = jnp.searchsorted(cum, u + 1)
            idx = (s[:, None] + jnp.arange(H)[None]) % c
            return jax.tree.map(lambda x: x[idx], buf.data)

        def one(st, k):
            k_s, k_u = jax.random.split(k)
            world, pi, tq, wo, po, scale, m = self.update(st, sample(k_s), k_u)
            st = st._replace(world=world, pi=pi, target_qs=tq, world_opt=wo, pi_opt=po,
                             scale=scale)  # fmt: skip
            return st, m

        n = cfg.updates_per_step * self.T
        out, m = jax.lax.scan(one, state._replace(buffer=None), jax.random.split(key, n))
        return out._replace(buffer=buf, updates=state.updates + n), jnp.mean(m, axis=0)

    # -- the loop ------------------------------------------------------------------------------

    def evaluate(self, state: TDMPCState, key: PRNGKey, episodes: int) -> np.ndarray:
        """The returns of ``episodes`` episodes of the planner without exploration noise."""
        keys = jax.random.split(key, episodes)
        if self.env is not None:
            run = lambda k: self.env_episode(state.world, state.pi, k, -1, 0.0)[0]  # noqa: E731
            return np.asarray([float(np.sum(run(k).reward)) for k in keys])
        fn = self.episode_fn("eval")
        return np.asarray(fn(state.world, state.pi, keys))

    def iterate(self, state: TDMPCState) -> tuple[TDMPCState, dict]:
        """One episode of the loop: the updates due, then one episode, stored."""
        cfg = self.cfg
        t0 = time.perf_counter()
        ep_i = int(state.episode)
        key, k_ep, k_train, k_eval = jax.random.split(state.key, 4)
        state = state._replace(key=key)
        row = {"episode": ep_i + 1, **{n: float("nan") for n in LOSSES}, "train_s": 0.0}
        if ep_i >= self.seed_episodes:  # the first time, G per seed agent step
            t = time.perf_counter()
            calls = self.seed_episodes if ep_i == self.seed_episodes else 1
            ms = []
            for k in jax.random.split(k_train, calls):
                state, m = self.train_fn(state, k)
                ms.append(m)
            m = np.mean(np.asarray(jax.device_get(ms)), axis=0)
            row |= dict(zip(LOSSES, map(float, m), strict=True))
            row["train_s"] = time.perf_counter() - t
        t = time.perf_counter()
        planned = ep_i >= self.seed_episodes
        if self.env is not None:
            trs, values, real = self.env_episode(state.world, state.pi, k_ep, ep_i, 1.0,
                                                 random=not planned)  # fmt: skip
        else:
            if planned:
                ep = self.episode_fn("plan")(state.world, state.pi, k_ep, state.episode,
                                             jnp.float32(1.0))  # fmt: skip
            else:
                ep = self.episode_fn("random")(k_ep, state.episode)
            jax.block_until_ready(ep)
            trs = ep.kept()
            values = np.asarray(ep.extras)[: trs.reward.shape[0]] if planned else None
            real = int(trs.reward.shape[0]) * cfg.action_repeat
        act_s = time.perf_counter() - t
        trs = acting.check_finite(trs, ep_i)
        steps = int(trs.reward.shape[0])
        state = state._replace(buffer=buffer_add(state.buffer, trs), episode=state.episode + 1,
                               env_steps=state.env_steps + real)  # fmt: skip
        row |= {"env_steps": int(state.env_steps), "return": float(np.sum(trs.reward)),
                "plan_ms": 1e3 * act_s / max(steps, 1) if planned else float("nan"),
                "plan_value": float(np.mean(values)) if planned else float("nan"),
                "eval_return": float("nan"), "updates": int(state.updates)}  # fmt: skip
        if cfg.eval_every and planned and (ep_i + 1) % cfg.eval_every == 0:
            row["eval_return"] = float(np.mean(self.evaluate(state, k_eval, cfg.eval_episodes)))
        row["episode_s"] = time.perf_counter() - t0
        self.state = state
        return state, row


__all__ = [
    "LOSSES",
    "PAPER",
    "Bins",
    "Net",
    "TDMPC",
    "TDMPCConfig",
    "TDMPCState",
    "WorldNets",
    "capacity_episodes",
    "init_nets",
    "make_net",
    "simnorm",
]
