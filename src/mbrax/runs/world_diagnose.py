"""Seeing a latent world model: open-loop predictions of a stored episode against what happened.

The model filters the first ``context`` observations of an episode (the posterior's mode,
:func:`mbrax.models.latent.observe` without noise), then imagines the next ``horizon`` steps
through the prior's mode under the actions that were taken, and decodes every imagined state
(:func:`mbrax.models.latent.decode`). What it predicted is set against what was observed:

- frames: a strip, the real frames above the imagined ones (PNG, and a GIF of both side by
  side), and the per-step pixel error, the mean absolute difference of the frames in [0, 1];
- vectors: each component real against predicted over the horizon (PNG), and the per-step
  RMSE over the components;
- the predicted reward of every imagined step against the real one.

:func:`open_loop` computes, :func:`write_open_loop` writes the files and ``world_model.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbrax.models.latent import WorldModel, decode, imagine, observe
from mbrax.models.latent.networks import preprocess


class OpenLoop(NamedTuple):
    """An open-loop prediction of ``horizon`` steps after ``context`` filtered ones."""

    real: np.ndarray  # [H, *obs_shape] what was observed at the predicted steps
    predicted: np.ndarray  # [H, *obs_shape] decoded (frames as uint8, vectors as floats)
    error: np.ndarray  # [H] per-step error (frames: mean |difference| in [0, 1]; RMSE)
    real_reward: np.ndarray  # [H]
    predicted_reward: np.ndarray  # [H]


def episode_steps(steps, index: np.ndarray):
    """The fields of a sequence replay's ``steps`` at ``index`` (numpy)."""
    return jax.tree.map(lambda x: np.asarray(x)[index], steps)


@jax.jit
def _predict(wm: WorldModel, obs, actions, is_first, future_actions):
    embeds = jax.vmap(wm.encoder)(obs)
    states, _, _ = observe(wm.rssm, embeds, actions, is_first, None)  # the posterior's mode
    imag = imagine(wm, states[-1], future_actions)
    decoded = jax.vmap(lambda s: decode(wm, s))(imag.states[1:])
    return decoded, imag.reward


def open_loop(wm: WorldModel, obs, actions, reward, context: int, horizon: int) -> OpenLoop:
    """Filter ``obs[:context]`` (step ``t`` holds ``a_(t-1)``, ``r_(t-1)``, as the sequence
    replay stores an episode), then predict ``obs[context:context + horizon]`` open loop
    under ``actions[context:context + horizon]``; ``reward[t]`` is the reward of reaching
    step ``t``."""
    n = context + horizon
    if context < 1 or horizon < 1 or obs.shape[0] < n:
        raise ValueError(f"an episode of {obs.shape[0]} steps has no {context} context and "
                         f"{horizon} predicted steps")  # fmt: skip
    first = np.zeros(context, bool)
    first[0] = True
    decoded, pred_r = _predict(wm, jnp.asarray(obs[:context]), jnp.asarray(actions[:context]),
                               jnp.asarray(first), jnp.asarray(actions[context:n]))  # fmt: skip
    decoded, real = np.asarray(decoded), np.asarray(obs[context:n])
    if real.ndim == 4:  # frames: the decoder's mean in [-0.5, 0.5]
        pred = np.clip(np.round((decoded + 0.5) * 255.0), 0, 255).astype(np.uint8)
        err = np.abs(np.asarray(preprocess(real)) - decoded.clip(-0.5, 0.5)).mean(axis=(1, 2, 3))
    else:
        pred = decoded
        err = np.sqrt(np.mean((decoded - real) ** 2, axis=-1))
    return OpenLoop(real, pred, err, np.asarray(reward[context:n]), np.asarray(pred_r))


def write_open_loop(ol: OpenLoop, out: Path, *, context: int, names=None) -> list[Path]:
    """The strip or the component plot, the reward plot, a GIF for frames, and
    ``world_model.json`` (the per-step errors) in ``out``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths, h = [], ol.error.shape[0]
    steps = np.arange(1, h + 1)
    if ol.real.ndim == 4:
        from PIL import Image

        strip = np.concatenate([np.concatenate(list(ol.real), 1),
                                np.concatenate(list(ol.predicted), 1)], 0)  # fmt: skip
        paths.append(out / "open_loop_strip.png")
        Image.fromarray(strip).save(paths[-1])
        pairs = zip(ol.real, ol.predicted, strict=True)
        frames = [Image.fromarray(np.concatenate([r, p], 1)) for r, p in pairs]
        paths.append(out / "open_loop.gif")
        frames[0].save(paths[-1], save_all=True, append_images=frames[1:], duration=100, loop=0)
    else:
        d = ol.real.shape[-1]
        fig, axes = plt.subplots(d, 1, figsize=(7, 1.6 * d + 0.6), sharex=True, squeeze=False)
        for j, ax in enumerate(axes[:, 0]):
            ax.plot(steps, ol.real[:, j], "k-", label="real")
            ax.plot(steps, ol.predicted[:, j], "C1--", label="open-loop prediction")
            ax.set_ylabel(names[j] if names else f"obs[{j}]")
        axes[0, 0].legend(loc="best", fontsize=8)
        axes[-1, 0].set_xlabel(f"steps predicted after {context} filtered")
        fig.tight_layout()
        paths.append(out / "open_loop_states.png")
        fig.savefig(paths[-1])
        plt.close(fig)
    fig, (ax_e, ax_r) = plt.subplots(1, 2, figsize=(10, 3.4))
    ax_e.plot(steps, ol.error, "o-")
    ax_e.set_xlabel("steps predicted open loop")
    ax_e.set_ylabel("mean |pixel error|" if ol.real.ndim == 4 else "RMSE")
    ax_r.plot(steps, ol.real_reward, "k-", label="real")
    ax_r.plot(steps, ol.predicted_reward, "C1--", label="predicted")
    ax_r.set_xlabel("steps predicted open loop")
    ax_r.set_ylabel("reward")
    ax_r.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "open_loop_error.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    summary = {"context": context, "horizon": h, "error": ol.error.tolist(),
               "error_kind": "mean_abs_pixel" if ol.real.ndim == 4 else "rmse",
               "reward_rmse": float(np.sqrt(np.mean((ol.real_reward - ol.predicted_reward)
                                                    ** 2)))}  # fmt: skip
    paths.append(out / "world_model.json")
    paths[-1].write_text(json.dumps(summary, indent=1) + "\n")
    return paths


__all__ = ["OpenLoop", "episode_steps", "open_loop", "write_open_loop"]
