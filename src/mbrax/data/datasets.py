"""Offline datasets: a replay buffer to and from Minari, the Farama standard for offline RL data.

A Minari dataset stores episodes (observations ``[T + 1, D]``, actions, rewards, terminations,
truncations). Export turns each episode of the buffer back into that form (the observation after
the last step is the last transition's ``next_obs``); import does the reverse, so a model can be
fitted offline on any Minari dataset with a Box observation and action space. Datasets live
where Minari keeps them (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``); nothing is
downloaded.
"""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np

from mbrax.data.buffer import ReplayBuffer, buffer_add, buffer_init
from mbrax.types import Transition


def _episodes(buf: ReplayBuffer) -> list[Transition]:
    """The buffer's episodes, oldest first, each in time order."""
    size, cap, ptr = int(buf.size), buf.capacity, int(buf.ptr)
    order = (np.arange(size) + (ptr - size)) % cap  # oldest to newest
    data = Transition(*(np.asarray(x)[order] for x in buf.data))
    episodes, start = [], 0
    for t in range(1, size + 1):
        if t == size or data.episode[t] != data.episode[t - 1]:
            episodes.append(Transition(*(x[start:t] for x in data)))
            start = t
    return episodes


def export_minari(
    buf: ReplayBuffer,
    dataset_id: str,
    *,
    env_id: str | None = None,
    act_low=None,
    act_high=None,
    algorithm_name: str = "mbrax",
    description: str | None = None,
):
    """Write the buffer's episodes as the Minari dataset ``dataset_id`` (e.g.
    ``"mbrax/cartpole-swingup/pets-v0"``); returns the MinariDataset."""
    import minari
    from minari.data_collector import EpisodeBuffer

    episodes = _episodes(buf)
    if not episodes:
        raise ValueError("the buffer holds no transitions to export")
    obs_dim = buf.data.obs.shape[1]
    act_dim = buf.data.action.shape[1]
    low = np.full(act_dim, -np.inf, np.float32) if act_low is None else np.asarray(act_low)
    high = np.full(act_dim, np.inf, np.float32) if act_high is None else np.asarray(act_high)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=np.concatenate([ep.obs, ep.next_obs[-1:]]).astype(np.float32),
            actions=ep.action.astype(np.float32),
            rewards=ep.reward.astype(np.float64),
            terminations=ep.terminated.astype(bool),
            truncations=ep.truncated.astype(bool),
            infos={},
        )
        for i, ep in enumerate(episodes)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # no eval env / env spec: stated here
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env_id,
            observation_space=gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            action_space=gymnasium.spaces.Box(low.astype(np.float32), high.astype(np.float32)),
            algorithm_name=algorithm_name,
            description=description or "transitions exported from an mbrax replay buffer",
        )


def import_minari(dataset_id: str, *, capacity: int | None = None) -> tuple[ReplayBuffer, dict]:
    """Load a local Minari dataset into a replay buffer.

    Returns ``(buffer, info)`` where info holds ``env_id`` (or None), ``obs_dim``, ``act_dim``
    and the action bounds. Raises ValueError for an unknown dataset or non-Box spaces.
    """
    import minari

    if dataset_id not in minari.list_local_datasets():
        raise ValueError(f"no local Minari dataset '{dataset_id}' (see `minari list local`)")
    ds = minari.load_dataset(dataset_id)
    obs_space, act_space = ds.observation_space, ds.action_space
    for what, sp in (("observation", obs_space), ("action", act_space)):
        if not isinstance(sp, gymnasium.spaces.Box) or len(sp.shape) != 1:
            raise ValueError(f"dataset '{dataset_id}': the {what} space must be a 1-D Box")
    total = int(ds.total_steps)
    buf = buffer_init(capacity or total, obs_space.shape[0], act_space.shape[0])
    for i, ep in enumerate(ds.iterate_episodes()):
        t = len(ep.actions)
        buf = buffer_add(buf, Transition(
            obs=np.asarray(ep.observations[:t], np.float32),
            action=np.asarray(ep.actions, np.float32),
            reward=np.asarray(ep.rewards, np.float32),
            next_obs=np.asarray(ep.observations[1 : t + 1], np.float32),
            terminated=np.asarray(ep.terminations, bool),
            truncated=np.asarray(ep.truncations, bool),
            episode=np.full((t,), i, np.int32),
        ))  # fmt: skip
    spec = ds.spec.env_spec
    info = {"env_id": spec.id if spec is not None else None, "obs_dim": obs_space.shape[0],
            "act_dim": act_space.shape[0], "act_low": act_space.low.tolist(),
            "act_high": act_space.high.tolist(), "episodes": ds.total_episodes,
            "steps": total}  # fmt: skip
    return buf, info
