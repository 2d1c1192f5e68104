"""AutoRally-scale MPPI on the rally task, planning through a learned 2-layer tanh MLP.

    .venv/bin/python benchmarks/mppi_rally.py [--steps 150] [--rounds 3] [--write]

The setting of Williams et al. 2017 (ICRA): 2,560 sampled control sequences of 2.5 s at 60 Hz
(horizon 150), fresh noise on every control step, one weighted-average update, dynamics from a
multi-layer perceptron with two hidden layers of 32 tanh units. As in the paper the network
predicts the body-frame velocities [vx, vy, r] one step ahead from the velocities and the
action (an mbrax model: ``ModelConfig(kind="deterministic", members=1, hidden=(32, 32),
activation="tanh")`` fitted with ``mbrax.models.fit`` on driving data of the true task), and the
pose [px, py, yaw] follows by Euler integration of the kinematics with the current velocities.

Controllers, closed loop on the true rally task (the planner sees the true state):

* ``plain``: the straightforward JAX version: the objective written for one sequence with the
  model's per-example ``predict`` (normalisation included) in a ``lax.scan`` over the horizon,
  ``vmap`` over the samples, ``mbrax.planners.mppi``; one jitted plan per control step, the
  action copied to the host and the true task stepped by a separate jitted call.
* ``fast`` (per call): the same planner with the rollout written for the whole batch, features
  by samples (``[32, N]``: the long axis contiguous for the tanh and the matmuls), the input and
  output normalisation folded into the first and last layers, the pose, reward and running
  return updated in the same loop body and nothing stacked over the horizon; one jitted call
  per control step that plans and steps the true task. On the CPU the two cores are made two
  JAX devices (``--xla_force_host_platform_device_count=2``) and the planner shards its samples
  over them (``mppi(..., sample_sharding=...)``): each core draws the noise and rolls out half
  of the samples, and only the weighted sums are reduced across the two.
* ``fast`` (fused episode): the whole closed-loop episode (plan, step, plan, ...) in one
  ``lax.scan``, as PETS runs its episodes; the figure is the episode's wall time per step.

Latency per control step is the median over ``--steps`` steps after two warm-up steps,
repeated ``--rounds`` times, the controllers taking turns step by step so that the machine's
load affects all alike (the fused episode runs after each round); the reported figure is the
median over rounds. ``--write`` saves
benchmarks/results/mppi_rally.json and the BENCHMARKS.md section (``mppi_vs_pytorch.py``
writes the same with the pytorch_mppi comparison added).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from datetime import date
from pathlib import Path
from typing import NamedTuple

# The CPU's cores as JAX devices, so that the samples can be split across them (set before
# JAX starts; on a GPU the flag changes nothing).
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_force_host_platform_device_count={min(os.cpu_count() or 1, 2)}"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import ROOT, git_rev, loaded, machine, update_section, write_results  # noqa: E402
from mbrax import tasks  # noqa: E402
from mbrax.data.buffer import buffer_add, buffer_init  # noqa: E402
from mbrax.models.ensemble import ModelConfig, make_model  # noqa: E402
from mbrax.models.fit import FitConfig, fit  # noqa: E402
from mbrax.planners.mppi import mppi  # noqa: E402
from mbrax.tasks import rally  # noqa: E402
from mbrax.tasks.rally import DT, rally_reward, track_frame  # noqa: E402
from mbrax.types import Transition  # noqa: E402

SAMPLES = 2560
HORIZON = 150
TEMPERATURE = 0.02
NOISE_STD = (0.3, 0.3)  # steering, throttle (actions in [-1, 1])
TARGET_MS = 1000.0 / 60.0
MODEL = ModelConfig(kind="deterministic", members=1, hidden=(32, 32), activation="tanh")
NPZ = ROOT / "benchmarks" / "out" / "rally_mlp.npz"

TASK = tasks.make("rally")


class Net(NamedTuple):
    """The velocity MLP with its normalisation folded in: v' = v + f(v, a), float32.

    ``f(z) = tanh(tanh(z @ w1 + b1) @ w2 + b2) @ w3 + b3`` on ``z = [vx, vy, r, steer, throttle]``;
    w1 [5, 32], w2 [32, 32], w3 [32, 3].
    """

    w1: jax.Array
    b1: jax.Array
    w2: jax.Array
    b2: jax.Array
    w3: jax.Array
    b3: jax.Array


# ----------------------------------------------------------------------------- model


def _driving_controller(x, target_speed):
    d, tx, ty = track_frame(x[0], x[1])
    heading = jnp.arctan2(ty, tx) + jnp.arctan(0.8 * d)
    err = jnp.angle(jnp.exp(1j * (heading - x[2])))
    steer = 1.5 * err - 0.1 * x[5]
    return jnp.stack([steer, 0.35 + 0.5 * (target_speed - x[3])])


@jax.jit
def _drive(key):
    """One 600-step episode of noisy driving: a track-following controller with a random target
    speed and smooth random action noise of the size of the planner's samples and more."""
    k_reset, k_speed, k_noise, k_scale = jax.random.split(key, 4)
    state, _ = TASK.reset(k_reset)
    speed = jax.random.uniform(k_speed, (), minval=2.0, maxval=8.0)
    scale = jax.random.uniform(k_scale, (), minval=0.3, maxval=1.0)
    kicks = jax.random.normal(k_noise, (TASK.spec.episode_len, 2))

    def body(carry, kick):
        s, ou = carry
        ou = 0.9 * ou + 0.45 * kick  # AR(1) noise with unit stationary std
        a = jnp.clip(_driving_controller(s.x, speed) + scale * ou, -1.0, 1.0)
        s2, _, _, _ = TASK.step(s, a)
        return (s2, ou), (s.x[3:], a, s2.x[3:])

    _, (v, a, v2) = lax.scan(body, (state, jnp.zeros(2)), kicks)
    return v, a, v2


def driving_data(key, episodes: int = 24):
    """Velocity transitions (v[T, 3], a[T, 2], v'[T, 3]) from noisy driving episodes."""
    v, a, v2 = jax.vmap(_drive)(jax.random.split(key, episodes))
    return v.reshape(-1, 3), a.reshape(-1, 2), v2.reshape(-1, 3), episodes


def fit_velocity_model(key, episodes: int = 24):
    """Fit the MLP on driving data; returns (model, params, fit result, held-out one-step RMSE
    per velocity and the RMSE of 60-step (1 s) open-loop predictions on fresh episodes)."""
    k_data, k_init, k_fit, k_test = jax.random.split(key, 4)
    v, a, v2, n_ep = driving_data(k_data, episodes)
    model = make_model(MODEL, 3, 2)
    steps = v.shape[0] // n_ep
    buf = buffer_init(v.shape[0], 3, 2)
    batch = Transition(
        obs=v,
        action=a,
        reward=jnp.zeros(v.shape[0]),
        next_obs=v2,
        terminated=jnp.zeros(v.shape[0], bool),
        truncated=jnp.tile(jnp.arange(steps) == steps - 1, n_ep),
        episode=jnp.repeat(jnp.arange(n_ep, dtype=jnp.int32), steps),
    )
    buf = buffer_add(buf, batch)
    params = model.init(k_init)
    cfg = FitConfig(learning_rate=3e-3, batch_size=256, max_epochs=150, patience=10,
                    weight_decay=0.0, bootstrap=False)  # fmt: skip
    params, result = fit(model, params, buf, k_fit, cfg)
    net = fold_network(params)
    tv, ta, tv2, _ = driving_data(k_test, 4)
    one_step = jax.vmap(lambda vv, aa: velocity_step(net, vv, aa))(tv, ta)
    rmse1 = np.sqrt(np.mean((np.asarray(one_step) - np.asarray(tv2)) ** 2, axis=0))
    # 1 s open loop from every 60th state of the test episodes
    tv_ep, ta_ep = tv.reshape(4, -1, 3), ta.reshape(4, -1, 2)
    starts = np.arange(0, tv_ep.shape[1] - 60, 60)

    def open_loop(v0, acts):
        return lax.scan(lambda vv, aa: (velocity_step(net, vv, aa),) * 2, v0, acts)[1][-1]

    pred = jax.vmap(jax.vmap(open_loop, (0, 0)), (0, 0))(
        tv_ep[:, starts], jnp.stack([ta_ep[:, s : s + 60] for s in starts], 1)
    )
    true = tv_ep[:, starts + 60]
    rmse60 = np.sqrt(np.mean((np.asarray(pred) - np.asarray(true)) ** 2, axis=(0, 1)))
    return model, params, result, rmse1, rmse60


def fold_network(params) -> Net:
    """Fold the input and output normalisers of a one-member model into its weights."""
    (w1, b1), (w2, b2), (w3, b3) = (
        (layer.weight[0].T.astype(jnp.float32), layer.bias[0].astype(jnp.float32))
        for layer in params.net.layers
    )
    mu_in, sd_in = params.in_norm.mean[0], params.in_norm.std[0]
    mu_out, sd_out = params.out_norm.mean[0], params.out_norm.std[0]
    w1f = w1 / sd_in[:, None]
    b1f = b1 - (mu_in / sd_in) @ w1
    return Net(w1f, b1f, w2, b2, w3 * sd_out[None, :], b3 * sd_out + mu_out)


def velocity_step(net: Net, v, a):
    """v[3], a[2] -> v'[3] through the folded network (one example)."""
    h = jnp.tanh(jnp.concatenate([v, a]) @ net.w1 + net.b1)
    h = jnp.tanh(h @ net.w2 + net.b2)
    return v + h @ net.w3 + net.b3


def save_npz(net: Net, path: Path = NPZ) -> Path:
    """The folded weights and the constants of the track and the reward, for the peers."""
    path.parent.mkdir(parents=True, exist_ok=True)
    consts = dict(dt=DT, straight=rally.STRAIGHT, radius=rally.RADIUS,
                  half_width=rally.HALF_WIDTH, v_target=rally.V_TARGET,
                  off_track=rally.OFF_TRACK)  # fmt: skip
    np.savez(path, **{k: np.asarray(v, np.float32) for k, v in net._asdict().items()}, **consts)
    return path


def load_npz(path: Path = NPZ) -> Net:
    with np.load(path) as f:
        return Net(*(jnp.asarray(f[k]) for k in Net._fields))


def kinematics(x, v):
    """Euler step of the pose [px, py, yaw] with the current body velocities v = [vx, vy, r]."""
    c, s = jnp.cos(x[2]), jnp.sin(x[2])
    return jnp.stack(
        [x[0] + (v[0] * c - v[1] * s) * DT, x[1] + (v[0] * s + v[1] * c) * DT, x[2] + v[2] * DT]
    )


# ----------------------------------------------------------------------------- objectives


def plain_objective(model, params, x0):
    """The straightforward objective: per-sequence scan with the model's ``predict``."""
    p = jax.tree.map(lambda leaf: leaf[0], params)

    def objective(key, actions):
        del key

        def one(seq):
            def step(carry, a):
                x, ret = carry
                v_next = model.predict(p, x[3:], a).mean
                x2 = jnp.concatenate([kinematics(x, x[3:]), v_next])
                return (x2, ret + rally_reward(x, a, x2)), None

            (_, ret), _ = lax.scan(step, (x0, jnp.zeros(())), seq)
            return ret

        returns = jax.vmap(one)(actions)
        return returns, jnp.zeros_like(returns)

    return objective


# the task's reward on the [features, N] layout: mapped over the last axis
_batch_reward = jax.vmap(rally_reward, in_axes=(None, 1, 1))


def batch_returns(net: Net, x0, actions):
    """Predicted returns[N] of ``actions[N, H, 2]`` from the state ``x0[6]``, the whole batch at
    once: the carry holds the state as [6, N] and the running return [N]."""
    n = actions.shape[0]
    acts = jnp.transpose(actions, (1, 2, 0))  # [H, 2, N]
    w1t, w2t, w3t = net.w1.T, net.w2.T, net.w3.T
    b1, b2, b3 = net.b1[:, None], net.b2[:, None], net.b3[:, None]

    def step(carry, a):
        x, ret = carry
        v = x[3:]
        h = jnp.tanh(w1t @ jnp.concatenate([v, a]) + b1)
        h = jnp.tanh(w2t @ h + b2)
        x2 = jnp.concatenate([kinematics(x, v), v + w3t @ h + b3])
        return (x2, ret + _batch_reward(None, a, x2)), None

    init = (jnp.broadcast_to(x0[:, None], (6, n)), jnp.zeros((n,), jnp.float32))
    (_, ret), _ = lax.scan(step, init, acts)
    return ret


def fast_objective(net: Net, x0):
    def objective(key, actions):
        del key
        returns = batch_returns(net, x0, actions)
        return returns, jnp.zeros_like(returns)

    return objective


# ----------------------------------------------------------------------------- controllers


def _sample_sharding():
    devices = jax.devices()
    if len(devices) < 2 or SAMPLES % len(devices):
        return None
    return NamedSharding(Mesh(np.array(devices), ("samples",)), PartitionSpec("samples"))


_PLANNER_KW = dict(horizon=HORIZON, low=TASK.spec.act_low, high=TASK.spec.act_high,
                   population=SAMPLES, iterations=1, temperature=TEMPERATURE,
                   noise_std=NOISE_STD, control_cost=True)  # fmt: skip
PLAIN_PLANNER = mppi(**_PLANNER_KW)
SHARDING = _sample_sharding()
PLANNER = mppi(**_PLANNER_KW, sample_sharding=SHARDING)


@jax.jit
def _plain_plan(pstate, key, x, params):
    model = make_model(MODEL, 3, 2)
    actions, pstate, _ = PLAIN_PLANNER.plan(pstate, key, x, plain_objective(model, params, x))
    return actions[0], pstate


_task_step = jax.jit(TASK.step)


def _control_step(planner):
    def control_step(carry, key, net):
        """Plan from the true state and step the true task: (task state, planner state)."""
        s, pstate = carry
        actions, pstate, _ = planner.plan(pstate, key, s.x, fast_objective(net, s.x))
        s2, _, r, _ = TASK.step(s, actions[0])
        return (s2, pstate), r

    return jax.jit(control_step)


_fast_control_step = _control_step(PLANNER)  # samples sharded over the devices (if several)
_fast_control_step_1dev = _control_step(PLAIN_PLANNER)  # the same on one device


@jax.jit
def fast_episode(net: Net, s0, pstate0, keys):
    """The closed loop fused into one ``lax.scan`` over ``keys[T]``: rewards[T], final x."""

    def body(carry, k):
        return _fast_control_step(carry, k, net)

    (s, _), rewards = lax.scan(body, (s0, pstate0), keys)
    return rewards, s.x


def _start():
    s, _ = TASK.reset(jax.random.key(7))
    return s


def run_fast_episode(net: Net, steps: int, seed: int = 0):
    """Wall time per step (s) of one fused episode, rewards and the final state."""
    keys = jax.random.split(jax.random.key(seed), steps)
    s0, p0 = _start(), PLANNER.init()
    t0 = time.perf_counter()
    rewards, x = fast_episode(net, s0, p0, keys)
    rewards = np.asarray(rewards)
    return (time.perf_counter() - t0) / steps, rewards, np.asarray(x)


# ----------------------------------------------------------------------------- driver


class PlainLoop:
    """The plain controller in closed loop, advanced one control step per call."""

    def __init__(self, params, seed: int = 0):
        self.params, self.s = params, _start()
        self.pstate, self.key = PLAIN_PLANNER.init(), jax.random.key(seed)

    def step(self):
        t0 = time.perf_counter()
        self.key, k = jax.random.split(self.key)
        a, self.pstate = _plain_plan(self.pstate, k, self.s.x, self.params)
        a = np.asarray(a)
        self.s, _, r, _ = _task_step(self.s, a)
        return time.perf_counter() - t0, float(r)


class FastLoop:
    """The fast controller (one jitted plan-and-step call) in closed loop, one step per call."""

    def __init__(self, net: Net, sharded: bool = True, seed: int = 0):
        self.net, self.carry, self.key = net, (_start(), PLANNER.init()), jax.random.key(seed)
        self.control_step = _fast_control_step if sharded else _fast_control_step_1dev

    def step(self):
        t0 = time.perf_counter()
        self.key, k = jax.random.split(self.key)
        self.carry, r = self.control_step(self.carry, k, self.net)
        r = float(r)  # the action has been applied; wait for the step to finish
        return time.perf_counter() - t0, r


def prepare(seed: int = 0):
    """Fit the model (or reuse it from benchmarks/out), and warm every controller up."""
    t0 = time.perf_counter()
    model, params, result, rmse1, rmse60 = fit_velocity_model(jax.random.key(seed))
    fit_s = time.perf_counter() - t0
    net = fold_network(params)
    save_npz(net)
    info = {"fit_s": fit_s, "epochs": result.epochs, "rmse1": rmse1, "rmse60": rmse60}
    for loop in (PlainLoop(params), FastLoop(net), FastLoop(net, sharded=False)):
        for _ in range(2):  # compile
            loop.step()
    return model, params, net, info


def mbrax_loops(params, net) -> dict:
    loops = {"plain": PlainLoop(params), "fast_call": FastLoop(net)}
    if SHARDING is not None:
        loops["fast_call_1dev"] = FastLoop(net, sharded=False)
    return loops


def measure_round(loops: dict, steps: int, limits: dict | None = None, episode_net=None):
    """One closed-loop episode per controller, the controllers taking turns step by step (so
    that the machine's load falls on all alike): {name: (median ms after 2 steps, mean reward)}.
    ``limits`` caps the steps of slow controllers; ``episode_net`` adds the fused episode."""
    limits = limits or {}
    times = {k: [] for k in loops}
    rewards = {k: [] for k in loops}
    for i in range(steps):
        for name, loop in loops.items():
            if i < limits.get(name, steps):
                t, r = loop.step()
                times[name].append(t)
                rewards[name].append(r)
    out = {k: (1e3 * float(np.median(times[k][2:])), float(np.mean(rewards[k]))) for k in loops}
    if episode_net is not None:
        per_step, r, _ = run_fast_episode(episode_net, steps)
        out["fast_episode"] = (1e3 * per_step, float(np.mean(r)))
    return out


CONTROLLERS = {
    "plain": "plain JAX (per-sequence scan, one jitted plan per step)",
    "fast_call": "mbrax, one jitted plan-and-step call per step, samples over 2 devices",
    "fast_call_1dev": "mbrax, one jitted plan-and-step call per step, one device",
    "fast_episode": "mbrax, closed-loop episode fused in one lax.scan",
    "pytorch_mppi": "pytorch_mppi 0.9.1 (torch CPU, 2 threads)",
    "pytorch_mppi_1t": "pytorch_mppi 0.9.1 (torch CPU, 1 thread)",
}

NOTES = """
Mean rewards are over each controller's own episode from the same start (3 m/s on the lower
straight; target 5 m/s); shorter episodes include more of the initial acceleration, so compare
them only between runs of equal length. What changed between the plain and the fast rollout,
each measured on this machine (microbenchmarks of the rollout alone, same load): the batch
written as one `lax.scan` with the features by samples layout instead of a per-sequence scan
under `vmap`; the pose, reward and return updated inside the loop body and nothing stacked per
step (stacking the per-step velocities made the loop about 2x slower, integrating the pose
afterwards with `jnp.cumsum` was slower than a scan, and precomputing the first layer's action
term for the whole horizon as one einsum cost more than the whole loop); normalisation folded
into the weights. XLA CPU flags tried
(`--xla_cpu_multi_thread_eigen=false`, `--xla_cpu_prefer_vector_width=512`,
`--xla_cpu_use_xnnpack`, `--xla_cpu_use_onednn`, `--xla_cpu_enable_fast_math`) gave no gain
beyond the run-to-run noise (measured while other jobs shared the cores), so none is set; XLA's
tanh is already a rational approximation and no cheaper one was tried. Splitting the samples
over the two cores as two devices helps only when both cores are free at once: each step ends
in a reduction across them, so under load the single-device call can be faster (both are
reported).
"""


def summarize(rounds: list[dict], info: dict, loads: list[float], command: str, extra_md=""):
    """Figures (medians over rounds) and the BENCHMARKS.md section."""
    names = [k for k in CONTROLLERS if k in rounds[0]]
    med = {k: float(np.median([r[k][0] for r in rounds])) for k in names}
    rew = {k: float(np.median([r[k][1] for r in rounds])) for k in names}
    figures = []
    for k in names:
        fig = {"name": f"{k}_ms_per_step", "value": round(med[k], 2), "unit": "ms"}
        if k.startswith("fast"):
            fig["target"] = {"max": round(TARGET_MS, 2)}
        figures.append(fig)
        figures.append({"name": f"{k}_hz", "value": round(1e3 / med[k], 1), "unit": "Hz"})
        figures.append({"name": f"{k}_mean_reward", "value": round(rew[k], 4), "unit": "per step"})
    best = min(med[k] for k in med if k.startswith("fast"))
    figures.append({"name": "speedup_fast_over_plain", "value": round(med["plain"] / best, 2),
                    "unit": "x"})  # fmt: skip
    if "pytorch_mppi" in med:
        peer = min(med[k] for k in med if k.startswith("pytorch_mppi"))
        figures.append({"name": "speedup_fast_over_pytorch_mppi",
                        "value": round(peer / best, 2), "unit": "x"})  # fmt: skip
        ratio = peer / med["plain"]
        figures.append({"name": "speedup_plain_over_pytorch_mppi", "value": round(ratio, 2),
                        "unit": "x"})  # fmt: skip
    rmse = round(float(np.mean(info["rmse60"])), 4)
    figures.append({"name": "model_rmse_1s_open_loop", "value": rmse, "unit": "m/s, rad/s"})
    load_list = ", ".join(f"{x:.1f}" for x in loads)
    load_note = (
        "; other jobs shared the 2 cores, so every figure is slower than on an idle machine, "
        "alike for all controllers"
        if loaded(loads)
        else ""
    )
    rows = "\n".join(
        f"| {CONTROLLERS[k]} | {med[k]:.1f} | {1e3 / med[k]:.1f} | {rew[k]:.3f} |" for k in names
    )
    met = "meets" if best <= TARGET_MS else f"misses by {best / TARGET_MS:.2f}x ({best:.1f} ms)"
    md = f"""## AutoRally-scale MPPI (rally task, learned MLP)

{date.today().isoformat()}, {machine()}, commit {git_rev()}; `{command}`.
MPPI with {SAMPLES} samples, horizon {HORIZON} (2.5 s at 60 Hz), fresh noise every step, one
update, temperature {TEMPERATURE}, noise std {NOISE_STD}, the information-theoretic control
cost; dynamics: an MLP with 2 hidden layers of 32 tanh units on the body velocities (fitted with
`mbrax.models.fit` in {info["fit_s"]:.0f} s; 1 s open-loop RMSE {np.mean(info["rmse60"]):.3f}),
pose by Euler kinematics. Closed loop on the true rally task, {info["steps"]} steps per round,
{len(rounds)} rounds, the controllers taking turns step by step; medians over rounds of the
per-step median.

| controller | ms / step | Hz | mean reward / step |
|---|---|---|---|
{rows}

Target 60 Hz ({TARGET_MS:.1f} ms per control step) on 2 CPU cores: the best mbrax controller
{met}. Load average during the rounds (`os.getloadavg()`, 1 min): {load_list}{load_note}.
{NOTES}{extra_md}"""
    return figures, md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args(argv)
    _, params, net, info = prepare()
    info["steps"] = args.steps
    print(f"model fitted in {info['fit_s']:.1f} s ({info['epochs']} epochs); one-step RMSE "
          f"{info['rmse1']}, 1 s open-loop RMSE {info['rmse60']}", flush=True)  # fmt: skip
    run_fast_episode(net, args.steps)  # compile
    rounds, loads = [], []
    for i in range(args.rounds):
        res = measure_round(mbrax_loops(params, net), args.steps, episode_net=net)
        rounds.append(res)
        loads.append(os.getloadavg()[0])
        print(f"round {i}: " + ", ".join(f"{k} {v[0]:.1f} ms (reward {v[1]:.3f})"
                                         for k, v in res.items())
              + f"; load {loads[-1]:.1f}", flush=True)  # fmt: skip
    figures, md = summarize(rounds, info, loads, "python benchmarks/mppi_rally.py --write")
    print(md)
    if args.write:
        write_results("mppi_rally", figures)
        update_section("mppi_rally", md)


if __name__ == "__main__":
    main()
