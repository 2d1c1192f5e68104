"""The TD-MPC2-style agent's planning (:mod:`mbrax.algos.tdmpc`): MPPI in the latent space with
the policy's trajectories in its population and Q as the terminal value, as an actor, as
compiled episodes of a pure-JAX task, and as one jitted call a step on a Python-stepped task.

:class:`LatentPlanning` is mixed into :class:`~mbrax.algos.tdmpc.TDMPC`; it reads the agent's
``cfg``, ``A``, ``gamma``, ``spec``, ``task``, ``env``, ``mid``/``half`` (the action bounds) and
``_compiled``, and its networks through ``encode``, ``next``, ``reward``, ``q_value`` and
``pi_sample``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mbrax import acting
from mbrax.algos.tdmpc_nets import Net, WorldNets
from mbrax.types import Array, PRNGKey, Transition


class LatentPlanning:
    """MPPI through the latent model (the planning half of the agent)."""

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
