"""Diagnostics of a learned model on held-out trajectories.

- k-step error against k: open-loop predictions along real trajectories (the real actions fed
  in, the model's own predictions fed back), the compounding error of the lectures;
- calibration of the one-step predictive distribution, per dimension: the reliability diagram
  (empirical coverage of central intervals against their nominal level) and the expected
  calibration error (ECE, the mean gap over levels; Kuleshov et al. 2018, "Accurate
  uncertainties for deep learning using calibrated regression");
- predicted against true, per state dimension;
- ensemble disagreement (spread of the members' means) against the actual error.

The ensemble's predictive distribution for one step is the moment-matched mixture of its
members' Gaussians: mean = average of the means, variance = average of the variances plus the
variance of the means.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtri

from mbrax.models.ensemble import DynamicsModel, EnsembleParams
from mbrax.types import Transition

LEVELS = np.linspace(0.05, 0.95, 19)


class Diagnosis(NamedTuple):
    k_step_rmse: np.ndarray  # [H] normalised RMSE of k-step predictions, k = 1..H
    k_step_rmse_per_dim: np.ndarray  # [H, D]
    coverage: np.ndarray  # [L, D] empirical coverage of the central intervals at LEVELS
    ece: np.ndarray  # [D] expected calibration error per dimension
    pred_mean: np.ndarray  # [T, D] one-step predicted means
    pred_std: np.ndarray  # [T, D] predictive std
    true_next: np.ndarray  # [T, D]
    disagreement: np.ndarray  # [T, D] std of the members' means
    error: np.ndarray  # [T, D] |predicted mean - true|
    disagreement_error_corr: float  # rank correlation of disagreement and error

    def summary(self) -> dict:
        return {
            "k_step_rmse": self.k_step_rmse.tolist(),
            "ece_per_dim": self.ece.tolist(),
            "ece_mean": float(self.ece.mean()),
            "one_step_rmse_per_dim": np.sqrt(np.mean(self.error**2, axis=0)).tolist(),
            "disagreement_error_spearman": self.disagreement_error_corr,
            "levels": LEVELS.tolist(),
            "coverage": self.coverage.tolist(),
            "transitions": int(self.true_next.shape[0]),
        }


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a))
    rb = np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def one_step_predictive(model: DynamicsModel, params: EnsembleParams, elites, obs, act):
    """Moment-matched ensemble prediction for a batch: (mean[T, D], var[T, D],
    member_means[K, T, D])."""
    sub = jax.tree.map(lambda x: x[jnp.asarray(elites)], params)

    def f(p):
        return jax.vmap(lambda o, a: model.predict(p, o, a)[:2])(obs, act)

    means, vars_ = jax.vmap(f)(sub)  # [K, T, D]
    mean = means.mean(0)
    var = vars_.mean(0) + means.var(0)
    return mean, var, means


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


def calibration(mean, std, y) -> tuple[np.ndarray, np.ndarray]:
    """Coverage[L, D] of central intervals at LEVELS, and ECE[D]."""
    z = np.abs((np.asarray(y) - np.asarray(mean)) / np.maximum(np.asarray(std), 1e-12))
    half = np.asarray(ndtri(0.5 + LEVELS / 2.0))  # |z| below this for a central interval
    coverage = np.stack([(z <= h).mean(0) for h in half])  # [L, D]
    ece = np.abs(coverage - LEVELS[:, None]).mean(0)
    return coverage, ece


def diagnose(model, params, elites, trajectories: list[Transition], horizon: int) -> Diagnosis:
    """Diagnose ``model`` on held-out ``trajectories`` (each a contiguous Transition [T])."""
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
    return Diagnosis(np.sqrt(np.mean(per_dim**2, axis=1)), per_dim, coverage, ece, mean, std, y,
                     disagreement, error, corr)  # fmt: skip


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
        ax.plot(LEVELS, d.coverage[:, i], "o-", ms=3, label=f"{names[i]} (ECE {d.ece[i]:.3f})")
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
