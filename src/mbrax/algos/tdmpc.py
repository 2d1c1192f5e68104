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

The networks and the two-hot bins are in :mod:`mbrax.algos.tdmpc_nets`, the planner, its actor
and the episodes in :mod:`mbrax.algos.tdmpc_plan` (:class:`LatentPlanning`, mixed in here).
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
from mbrax.algos.tdmpc_nets import Bins, Net, WorldNets, init_nets, make_net, simnorm
from mbrax.algos.tdmpc_plan import LatentPlanning
from mbrax.data.buffer import ReplayBuffer, buffer_add, buffer_grow, buffer_init, sequence_starts
from mbrax.tasks.base import Task
from mbrax.tasks.repeat import action_repeat
from mbrax.types import Array, PRNGKey, Transition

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


class TDMPC(LatentPlanning):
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


__all__ = ["LOSSES", "PAPER", "Bins", "Net", "TDMPC", "TDMPCConfig", "TDMPCState", "WorldNets",
           "capacity_episodes", "init_nets", "make_net", "simnorm"]  # fmt: skip
