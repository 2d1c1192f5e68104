"""Diagnostics of a learned model on held-out trajectories.

- k-step error against k: open-loop predictions along real trajectories (the real actions fed
  in, the model's own predictions fed back), the compounding error of the lectures;
- calibration of the one-step predictive distribution, per dimension: the reliability diagram
  (empirical coverage of central intervals against their nominal level) and the expected
  calibration error (ECE, the mean gap over levels; Kuleshov et al. 2018, "Accurate
  uncertainties for deep learning using calibrated regression");
- predicted against true, per state dimension;
- ensemble disagreement (spread of the members' means) against the actual error;
- with a recalibration (``models.calibration``: the model's own, or one fitted on another
  episode), the same calibration after it, one step (exact) and ``CAL_K`` steps (sampled
  particles through the recalibrated model against those through the raw one).

The ensemble's predictive distribution for one step is the moment-matched mixture of its
members' Gaussians: mean = average of the means, variance = average of the variances plus the
variance of the means.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtri

from mbrax.models.calibration import recalibrated_pit
from mbrax.models.ensemble import DynamicsModel, EnsembleParams, predictive, uncalibrated
from mbrax.types import Transition

LEVELS = np.linspace(0.05, 0.95, 19)


CAL_K = 10  # steps of the multi-step calibration


class Diagnosis(NamedTuple):
    k_step_rmse: np.ndarray  # [H] normalised RMSE of k-step predictions, k = 1..H
    k_step_rmse_per_dim: np.ndarray  # [H, D]
    coverage: np.ndarray  # [L, D] empirical coverage of the central intervals at LEVELS
    ece: np.ndarray  # [D] expected calibration error per dimension (the raw model)
    pred_mean: np.ndarray  # [T, D] one-step predicted means
    pred_std: np.ndarray  # [T, D] predictive std
    true_next: np.ndarray  # [T, D]
    disagreement: np.ndarray  # [T, D] std of the members' means
    error: np.ndarray  # [T, D] |predicted mean - true|
    disagreement_error_corr: float  # rank correlation of disagreement and error
    coverage_after: np.ndarray | None = None  # [L, D] after the recalibration
    ece_after: np.ndarray | None = None  # [D]
    ece_k: np.ndarray | None = None  # [D] CAL_K-step ECE of sampled particles, raw
    ece_k_after: np.ndarray | None = None  # [D] the same through the recalibrated model

    def summary(self) -> dict:
        out = {
            "k_step_rmse": self.k_step_rmse.tolist(),
            "ece_per_dim": self.ece.tolist(),
            "ece_mean": float(self.ece.mean()),
            "one_step_rmse_per_dim": np.sqrt(np.mean(self.error**2, axis=0)).tolist(),
            "disagreement_error_spearman": self.disagreement_error_corr,
            "levels": LEVELS.tolist(),
            "coverage": self.coverage.tolist(),
            "transitions": int(self.true_next.shape[0]),
        }
        for name in ("coverage_after", "ece_after", "ece_k", "ece_k_after"):
            v = getattr(self, name)
            if v is not None:
                out[name] = np.asarray(v).tolist()
        if self.ece_after is not None:
            out["ece_after_mean"] = float(np.mean(self.ece_after))
        return out


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a))
    rb = np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def one_step_predictive(model: DynamicsModel, params: EnsembleParams, elites, obs, act):
    """Moment-matched ensemble prediction for a batch: (mean[T, D], var[T, D],
    member_means[K, T, D]) of the raw networks (no recalibration)."""
    return predictive(model, params, elites, obs, act, calibrated=False)


def k_step_errors(model, params, elites, traj: Transition, horizon: int, scale) -> np.ndarray:
    """[H, D] RMSE of k-step open-loop predictions (ensemble mean), normalised by ``scale``.

    ``traj`` is one contiguous trajectory with leading axis [T]; every start t with t + H <= T
    is used.
    """
    sub = jax.tree.map(lambda x: x[jnp.asarray(elites)], params)
    t_len = traj.obs.shape[0]
    starts = np.arange(0, t_len - horizon + 1)
    if len(starts) == 0:
        raise ValueError(f"held-out trajectory of {t_len} steps is shorter than horizon {horizon}")
    acts = jnp.stack([traj.action[s : s + horizon] for s in starts])  # [N, H, A]
    truth = jnp.stack([traj.next_obs[s : s + horizon] for s in starts])  # [N, H, D]

    def roll(o0, a_seq):
        def step(o, a):
            m = jax.vmap(lambda p: model.predict(p, o, a)[0])(sub).mean(0)
            return m, m

        return jax.lax.scan(step, o0, a_seq)[1]

    pred = jax.jit(jax.vmap(roll))(traj.obs[starts], acts)
    err = (pred - truth) / scale
    return np.sqrt(np.mean(np.asarray(err) ** 2, axis=0))


def calibration_of_pit(p) -> tuple[np.ndarray, np.ndarray]:
    """Coverage[L, D] of central intervals at LEVELS, and ECE[D], from the probability integral
    transforms ``p[T, D]`` of the targets (in the central interval of level l: |p - 1/2| <= l/2)."""
    dist = np.abs(np.asarray(p) - 0.5)
    coverage = np.stack([(dist <= lv / 2.0).mean(0) for lv in LEVELS])  # [L, D]
    return coverage, np.abs(coverage - LEVELS[:, None]).mean(0)


def calibration(mean, std, y) -> tuple[np.ndarray, np.ndarray]:
    """Coverage[L, D] of central intervals at LEVELS, and ECE[D], of ``N(mean, std^2)``."""
    z = np.abs((np.asarray(y) - np.asarray(mean)) / np.maximum(np.asarray(std), 1e-12))
    half = np.asarray(ndtri(0.5 + LEVELS / 2.0))  # |z| below this for a central interval
    coverage = np.stack([(z <= h).mean(0) for h in half])  # [L, D]
    ece = np.abs(coverage - LEVELS[:, None]).mean(0)
    return coverage, ece


def k_step_calibration(model, params, elites, trajs, k: int, key, samples: int = 8):
    """ECE[D] of ``k``-step predictions by sampled particles (each member, ``samples`` noise
    draws each, the real actions fed in), moment-matched at step k, over every start."""
    sub = jax.tree.map(lambda x: x[jnp.asarray(elites)], params)
    o0, acts, ys = [], [], []
    for t in trajs:
        n = t.obs.shape[0] - k + 1
        if n <= 0:
            continue
        o0.append(np.asarray(t.obs[:n]))
        acts.append(np.stack([np.asarray(t.action[s : s + k]) for s in range(n)]))
        ys.append(np.asarray(t.next_obs[k - 1 : k - 1 + n]))
    if not o0:
        return None
    final = _particles(model, sub, jnp.asarray(np.concatenate(o0)),
                       jnp.asarray(np.concatenate(acts)), key, samples)  # fmt: skip
    final = np.asarray(final)  # [N, K * S, D]
    mean, std = final.mean(1), final.std(1)
    return calibration(mean, std, np.concatenate(ys))[1]


@functools.partial(jax.jit, static_argnums=(0, 5))
def _particles(model, sub, obs0, acts, key, samples):
    def roll(o0, a_seq, key):
        def member_roll(p, key):
            def step(o, xs):
                a, kk = xs
                o = model.predict(p, o, a, key=kk).mean
                return o, None

            keys = jax.random.split(key, a_seq.shape[0])
            return jax.lax.scan(step, o0, (a_seq, keys))[0]

        n_mem = jax.tree.leaves(sub)[0].shape[0]
        ks = jax.random.split(key, n_mem * samples).reshape(n_mem, samples, -1)
        out = jax.vmap(lambda p, kk: jax.vmap(lambda k1: member_roll(p, k1))(kk))(sub, ks)
        return out.reshape(-1, o0.shape[-1])

    keys = jax.random.split(key, obs0.shape[0])
    return jax.vmap(roll)(obs0, acts, keys)


def diagnose(model, params, elites, trajectories: list[Transition], horizon: int, *,
             recalibrated=None, key=None) -> Diagnosis:  # fmt: skip
    """Diagnose ``model`` on held-out ``trajectories`` (each a contiguous Transition [T]).

    ``recalibrated``: ``(model, params)`` of the same ensemble with a recalibration
    (``params.cal``), whose calibration is reported after the raw one's; ``key`` draws the
    particles of the multi-step calibration."""
    obs = jnp.concatenate([t.obs for t in trajectories])
    act = jnp.concatenate([t.action for t in trajectories])
    y = np.asarray(jnp.concatenate([t.next_obs for t in trajectories]))
    mean, var, means = one_step_predictive(model, params, elites, obs, act)
    mean, std = np.asarray(mean), np.sqrt(np.asarray(var))
    coverage, ece = calibration(mean, std, y)
    scale = np.maximum(y.std(0), 1e-6)
    per_traj = [k_step_errors(model, params, elites, t, min(horizon, t.obs.shape[0]), scale)
                for t in trajectories if t.obs.shape[0] >= 2]  # fmt: skip
    h = min(p.shape[0] for p in per_traj)
    per_dim = np.mean([p[:h] for p in per_traj], axis=0)
    disagreement = np.asarray(means.std(0))
    error = np.abs(mean - y)
    corr = _spearman(disagreement.ravel(), error.ravel())
    extra = {}
    if recalibrated is not None:
        key = jax.random.PRNGKey(0) if key is None else key
        raw_model, raw_params = uncalibrated(model, params)
        cal_model, cal_params = recalibrated
        cal = jax.tree.map(lambda x: x[0], cal_params.cal)
        cov_after, ece_after = calibration_of_pit(recalibrated_pit(cal, mean, std, y))
        extra = dict(coverage_after=cov_after, ece_after=ece_after,
                     ece_k=k_step_calibration(raw_model, raw_params, elites, trajectories,
                                              CAL_K, key),
                     ece_k_after=k_step_calibration(cal_model, cal_params, elites, trajectories,
                                                    CAL_K, key))  # fmt: skip
    return Diagnosis(np.sqrt(np.mean(per_dim**2, axis=1)), per_dim, coverage, ece, mean, std, y,
                     disagreement, error, corr, **extra)  # fmt: skip


def plot_diagnosis(d: Diagnosis, out: Path, dim_names: list[str] | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_dim = d.true_next.shape[1]
    names = dim_names or [f"x{i}" for i in range(n_dim)]
    paths = []

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    k = np.arange(1, len(d.k_step_rmse) + 1)
    for i in range(n_dim):
        ax.plot(k, d.k_step_rmse_per_dim[:, i], alpha=0.5, label=names[i])
    ax.plot(k, d.k_step_rmse, "k-", lw=2, label="all")
    ax.set_xlabel("prediction steps k")
    ax.set_ylabel("RMSE / std of the state")
    ax.set_title("k-step prediction error")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "diagnose_k_step.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=120)
    for i in range(n_dim):
        line = ax.plot(LEVELS, d.coverage[:, i], "o-", ms=3,
                       label=f"{names[i]} (ECE {d.ece[i]:.3f})")[0]  # fmt: skip
        if d.coverage_after is not None:
            ax.plot(LEVELS, d.coverage_after[:, i], "s--", ms=3, color=line.get_color(),
                    label=f"{names[i]} recalibrated ({d.ece_after[i]:.3f})")  # fmt: skip
    ax.plot([0, 1], [0, 1], "k--", lw=1)
    ax.set_xlabel("nominal coverage of the central interval")
    ax.set_ylabel("empirical coverage")
    ax.set_title("reliability diagram (one step)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / "diagnose_calibration.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    fig, axes = plt.subplots(1, n_dim, figsize=(3 * n_dim, 3), dpi=100, squeeze=False)
    for i, ax in enumerate(axes[0]):
        ax.scatter(d.true_next[:, i], d.pred_mean[:, i], s=3, alpha=0.4)
        lo, hi = d.true_next[:, i].min(), d.true_next[:, i].max()
        ax.plot([lo, hi], [lo, hi], "k--", lw=1)
        ax.set_title(names[i])
        ax.set_xlabel("true")
    axes[0][0].set_ylabel("predicted (one step)")
    fig.tight_layout()
    paths.append(out / "diagnose_predicted_vs_true.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(4.5, 4), dpi=120)
    ax.scatter(d.disagreement.ravel() + 1e-9, d.error.ravel() + 1e-9, s=2, alpha=0.3)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("ensemble disagreement (std of member means)")
    ax.set_ylabel("actual error |mean - true|")
    ax.set_title(f"Spearman {d.disagreement_error_corr:.2f}")
    fig.tight_layout()
    paths.append(out / "diagnose_disagreement.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths


def split_episodes(data: Transition, size: int, episodes) -> list[Transition]:
    """The trajectories of the given episode ids, each in time order."""
    ep = np.asarray(data.episode[:size])
    out = []
    for e in episodes:
        idx = np.nonzero(ep == e)[0]
        out.append(jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[idx]), data))
    return out


def write_summary(out: Path, d: Diagnosis, extra: dict) -> Path:
    path = out / "diagnose.json"
    path.write_text(json.dumps({**extra, **d.summary()}, indent=2) + "\n")
    return path
