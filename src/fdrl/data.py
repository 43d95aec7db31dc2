"""Offline data of one client: collection (random + noisy expert), Minari storage, minibatches.

Each client's data is two Minari datasets (arrow format) split by whole episodes,
``data/<task>/train`` and ``data/<task>/validation``, plus ``data/<task>/manifest.json`` (counts,
seeds, success rates, package versions). In memory a split is a flat ``Transitions`` table.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from fdrl.config import CollectSection
from fdrl.envs import ACTION_DIM, EPISODE_STEPS, OBS_DIM, check_task, expert_policy, make_env
from fdrl.errors import DataError
from fdrl.io import (
    environment,
    fsync_directory,
    fsync_tree,
    installed_versions,
    normal_permissions,
    read_json,
    sha256_file,
    write_json,
)
from fdrl.progress import NULL_PROGRESS, Progress

SPLITS = ("train", "validation")


@dataclass
class Transitions:
    """A flat table of transitions (s, a, r, s') with per-row episode bookkeeping."""

    observations: np.ndarray  # [T, 39] float32
    actions: np.ndarray  # [T, 4] float32
    rewards: np.ndarray  # [T] float32
    next_observations: np.ndarray  # [T, 39] float32
    terminations: np.ndarray  # [T] bool
    truncations: np.ndarray  # [T] bool
    episode_ids: np.ndarray  # [T] int64, the episode's index within the client's collection
    expert: np.ndarray  # [T] bool, whether the row comes from an expert episode

    def __len__(self) -> int:
        return len(self.rewards)

    def take(self, index: np.ndarray) -> Transitions:
        """The rows at ``index`` as a new table."""
        return Transitions(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concatenate(parts: list[Transitions]) -> Transitions:
        return Transitions(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Transitions)})

    @staticmethod
    def of_episode(observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminations: np.ndarray,
                   truncations: np.ndarray, episode_id: int, expert: bool) -> Transitions:
        """One episode's rows (``observations`` has one row more than ``actions``), as float32."""
        obs, steps = np.asarray(observations, dtype=np.float32), len(actions)
        return Transitions(obs[:-1], np.asarray(actions, dtype=np.float32), np.asarray(rewards, dtype=np.float32),
                           obs[1:], np.asarray(terminations, dtype=bool), np.asarray(truncations, dtype=bool),
                           np.full(steps, episode_id, dtype=np.int64), np.full(steps, expert))


@dataclass
class Episode:
    """One collected episode: observations has one row more than actions."""

    observations: np.ndarray  # [T+1, 39] float64
    actions: np.ndarray  # [T, 4] float32
    rewards: np.ndarray  # [T] float64
    terminations: np.ndarray  # [T] bool
    truncations: np.ndarray  # [T] bool
    success: bool
    expert: bool
    seed: int


@dataclass
class ClientData:
    """One client's offline data, split by whole episodes."""

    task: str
    train: Transitions
    validation: Transitions


# ----------------------------------------------------------------------------- collection


def _rollout(env, act, noise: np.ndarray, expert: bool, seed: int) -> Episode:
    """One episode of ``act(obs) + noise[t]`` (clipped to [-1, 1]); ``len(noise)`` is the step budget."""
    obs, _ = env.reset()
    steps = len(noise)
    observations = np.empty((steps + 1, OBS_DIM))
    actions = np.empty((steps, ACTION_DIM), dtype=np.float32)
    rewards = np.empty(steps)
    terms = np.zeros(steps, dtype=bool)
    truncs = np.zeros(steps, dtype=bool)
    observations[0] = obs
    success = False
    t = 0
    while t < steps:
        action = np.clip(act(obs) + noise[t], -1.0, 1.0)
        obs, rewards[t], terms[t], truncated, info = env.step(action)
        observations[t + 1], actions[t] = obs, action
        success = success or bool(info["success"])
        t += 1
        if terms[t - 1] or truncated:
            break
    truncs[t - 1] = not terms[t - 1]
    return Episode(observations[:t + 1], actions[:t], rewards[:t], terms[:t], truncs[:t], success, expert, seed)


def client_seed(seed: int, task: str) -> int:
    """A per-client seed derived from the run seed and the task name (stable across task subsets)."""
    return int(np.random.SeedSequence([seed, *check_task(task).encode()]).generate_state(1)[0])


def collect_episodes(task: str, cfg: CollectSection, seed: int, episode_steps: int = EPISODE_STEPS,
                     progress: Progress = NULL_PROGRESS, env=None) -> list[Episode]:
    """Roll out ``cfg.random_episodes`` random and ``cfg.expert_episodes`` noisy-expert episodes.

    The same ``(task, cfg, seed)`` gives identical arrays: the environment is seeded through
    ``gym.make(..., seed=)`` and actions and noise come from one ``numpy`` generator. ``env`` may be a
    fresh ``make_env(task, client_seed(seed, task), episode_steps)`` made by the caller (benchmarks do,
    to time stepping apart from MetaWorld's slow environment construction).
    """
    env_seed = client_seed(seed, task)
    env = make_env(task, env_seed, episode_steps) if env is None else env
    rng = np.random.default_rng(env_seed)
    expert = expert_policy(task)

    zero_action = np.zeros(ACTION_DIM, dtype=np.float32)
    episodes = []
    progress.start(f"collect {task}", cfg.random_episodes + cfg.expert_episodes)
    for _ in range(cfg.random_episodes):  # uniform random actions: zero "policy" + U(-1, 1) noise
        noise = rng.uniform(-1.0, 1.0, (episode_steps, ACTION_DIM)).astype(np.float32)
        episodes.append(_rollout(env, lambda obs: zero_action, noise, False, env_seed))
        progress.advance(f"collect {task}")
    for _ in range(cfg.expert_episodes):  # scripted expert + Gaussian noise for coverage
        noise = rng.normal(0.0, cfg.expert_action_noise, (episode_steps, ACTION_DIM)).astype(np.float32)
        episodes.append(_rollout(env, expert, noise, True, env_seed))
        progress.advance(f"collect {task}")
    env.close()
    return episodes


def split_episodes(episodes: list[Episode], validation_fraction: float, seed: int) -> dict[str, list[int]]:
    """Episode indices per split: whole episodes, stratified so both kinds appear in each split."""
    rng = np.random.default_rng(seed)
    splits: dict[str, list[int]] = {"train": [], "validation": []}
    for is_expert in (False, True):
        ids = np.array([i for i, ep in enumerate(episodes) if ep.expert == is_expert])
        if len(ids) == 0:
            continue
        ids = rng.permutation(ids)
        n_val = int(round(validation_fraction * len(ids)))
        if validation_fraction > 0 and len(episodes) >= 2:
            n_val = min(max(n_val, 1), len(ids) - 1) if len(ids) > 1 else n_val
        splits["validation"] += sorted(ids[:n_val].tolist())
        splits["train"] += sorted(ids[n_val:].tolist())
    if not splits["train"] or (validation_fraction > 0 and not splits["validation"]):
        raise DataError("too few episodes to split into train and validation; collect more episodes")
    return {k: sorted(v) for k, v in splits.items()}


# ----------------------------------------------------------------------------- Minari storage


def _write_minari(episodes: list[Episode], ids: list[int], dataset_name: str, destination: Path) -> None:
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = [
        EpisodeBuffer(id=k, seed=episodes[i].seed, observations=list(episodes[i].observations),
                      actions=list(episodes[i].actions), rewards=list(episodes[i].rewards),
                      terminations=list(episodes[i].terminations), truncations=list(episodes[i].truncations))
        for k, i in enumerate(ids)
    ]
    with (tempfile.TemporaryDirectory(dir=destination.parent, prefix=".minari-") as tmp, warnings.catch_warnings(),
          environment({"MINARI_DATASETS_PATH": tmp})):
        warnings.simplefilter("ignore")  # Minari's advice on optional metadata (permalink, e-mail, eval env)
        minari.create_dataset_from_buffers(
            dataset_id=f"fdrl/{dataset_name}-v0", buffer=buffers, algorithm_name="random+noisy-expert",
            observation_space=gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64),
            action_space=gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32), data_format="arrow",
            author="fdrl", description="F-DRL offline trajectories (random + noisy scripted expert)",
        )
        created = Path(tmp) / "fdrl" / f"{dataset_name}-v0" / "data"
        if destination.exists():
            shutil.rmtree(destination)
        os.replace(created, destination)


def write_client_dataset(task: str, episodes: list[Episode], cfg: CollectSection, seed: int,
                         directory: Path) -> dict:
    """Write one client's train/validation Minari datasets and manifest into ``directory``, atomically.

    Everything is built in a hidden sibling folder and renamed onto ``directory`` at the end, so a
    killed collection never leaves a half-written dataset that looks complete.
    """
    directory = Path(directory).absolute()  # Minari resolves relative paths against its own root
    directory.parent.mkdir(parents=True, exist_ok=True)
    splits = split_episodes(episodes, cfg.validation_fraction, client_seed(seed, task) + 1)
    staging = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}-"))
    normal_permissions(staging, directory=True)
    try:
        short = task.removesuffix("-v3")
        for split, ids in splits.items():
            if ids:
                _write_minari(episodes, ids, f"{short}-{split}", staging / split)

        def rate(expert: bool) -> float | None:
            eps = [e for e in episodes if e.expert == expert]
            return 100.0 * float(np.mean([e.success for e in eps])) if eps else None

        manifest = {
            "task": task, "seed": seed, "env_seed": client_seed(seed, task),
            "random_episodes": cfg.random_episodes, "expert_episodes": cfg.expert_episodes,
            "expert_action_noise": cfg.expert_action_noise, "episode_steps": max(len(e.actions) for e in episodes),
            "splits": {k: {"episodes": v, "transitions": int(sum(len(episodes[i].actions) for i in v))}
                       for k, v in splits.items()},
            "expert_episodes_ids": [i for i, e in enumerate(episodes) if e.expert],
            "success_rate": {"random": rate(False), "expert": rate(True)},
            "expert_warning": expert_warning(task, episodes),
            "observation_shape": [OBS_DIM], "action_shape": [ACTION_DIM], "format": "minari-arrow",
            "versions": installed_versions(("fdrl", "metaworld", "mujoco", "gymnasium", "minari", "numpy", "torch")),
        }
        manifest["sha256"] = file_digests(staging)
        write_json(staging / "manifest.json", manifest)
        fsync_tree(staging)
        if directory.exists():
            shutil.rmtree(directory)
        os.replace(staging, directory)
        fsync_directory(directory.parent)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return manifest


def file_digests(directory: Path) -> dict[str, str]:
    """sha256 of every file under ``directory`` but the manifest (relative path -> hex digest)."""
    return {p.relative_to(directory).as_posix(): sha256_file(p)
            for p in sorted(Path(directory).rglob("*")) if p.is_file() and p.name != "manifest.json"}


def _check_digests(directory: Path, digests: dict[str, str]) -> None:
    """Arrow files carry no checksum: a flipped byte would load as silently wrong numbers."""
    for name, digest in digests.items():
        path = directory / name
        if not path.is_file() or sha256_file(path) != digest:
            raise DataError(f"dataset file {path} is missing or corrupt (its sha256 differs from the manifest); "
                            f"delete {directory} and rerun `fdrl collect`")


def dataset_complete(directory: Path) -> bool:
    """A client dataset is complete when its manifest exists (it is renamed into place last)."""
    return (Path(directory) / "manifest.json").is_file()


def _read_split(path: Path, task: str, episode_ids: list[int], expert_ids: set[int]) -> Transitions:
    from minari import MinariDataset

    if not path.is_dir():
        raise DataError(f"dataset split {path} is missing; delete {path.parent} and rerun `fdrl collect`")
    try:
        dataset = MinariDataset(str(path))
        parts = []
        if dataset.total_episodes != len(episode_ids):
            raise DataError(f"dataset {path} holds {dataset.total_episodes} episodes but its manifest lists "
                            f"{len(episode_ids)}; delete {path.parent} and rerun `fdrl collect`")
        for k, episode in enumerate(dataset.iterate_episodes()):
            obs = np.asarray(episode.observations, dtype=np.float32)
            actions = np.asarray(episode.actions, dtype=np.float32)
            if obs.ndim != 2 or obs.shape[1] != OBS_DIM or actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
                raise DataError(
                    f"dataset {path} has observations of shape {obs.shape[1:]} and actions of shape "
                    f"{actions.shape[1:]}, but {task} needs ({OBS_DIM},) and ({ACTION_DIM},); "
                    f"delete it and rerun `fdrl collect`")
            parts.append(Transitions.of_episode(obs, actions, episode.rewards, episode.terminations,
                                                episode.truncations, episode_ids[k], episode_ids[k] in expert_ids))
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"dataset {path} is truncated or corrupt ({type(exc).__name__}: {exc}); "
                        f"delete {path.parent} and rerun `fdrl collect`") from None
    if not parts:
        raise DataError(f"dataset {path} holds no episodes; delete {path.parent} and rerun `fdrl collect`")
    table = Transitions.concatenate(parts)
    if not (np.isfinite(table.observations).all() and np.isfinite(table.actions).all()):
        raise DataError(f"dataset {path} holds NaN or inf values; delete {path.parent} and rerun `fdrl collect`")
    return table


def load_client_data(directory: Path, task: str) -> ClientData:
    """Read one client's train and validation splits written by ``write_client_dataset``."""
    directory = Path(directory)
    if not dataset_complete(directory):
        raise DataError(f"no complete dataset for {task} in {directory}; run `fdrl collect` first")
    manifest = read_json(directory / "manifest.json")
    if manifest.get("task") != task:
        raise DataError(f"dataset {directory} was collected for {manifest.get('task')!r}, not {task!r}; "
                        f"delete it and rerun `fdrl collect`")
    _check_digests(directory, manifest.get("sha256", {}))
    expert_ids = set(manifest["expert_episodes_ids"])
    return ClientData(task, *(_read_split(directory / split, task, manifest["splits"][split]["episodes"], expert_ids)
                              for split in SPLITS))


def expert_warning(task: str, episodes: list[Episode]) -> str | None:
    """A one-line warning when ``task``'s scripted expert failed in some of its collected (noisy) expert episodes,
    naming its success rate; None when every expert episode succeeded or none was collected. A task whose expert
    never succeeds gives a dataset without successful behaviour: its pretraining and downstream results say less."""
    expert = [e.success for e in episodes if e.expert]
    if not expert or all(expert):
        return None
    wins = int(sum(expert))
    return (f"warning: {task}'s scripted expert succeeded in {wins} of {len(expert)} collected expert episodes "
            f"({100.0 * wins / len(expert):.0f}%); its dataset is kept, with this rate in its manifest "
            f"(expert_warning)" + ("; it has no successful expert behaviour" if wins == 0 else ""))


def collect_client(task: str, cfg: CollectSection, seed: int, directory: Path, episode_steps: int = EPISODE_STEPS,
                   progress: Progress = NULL_PROGRESS, env=None) -> dict:
    """Collect and write one client's dataset; returns its manifest. An expert that did not succeed in every
    collected expert episode is reported through ``progress.info`` (``expert_warning``) and in the manifest."""
    episodes = collect_episodes(task, cfg, seed, episode_steps, progress, env)
    manifest = write_client_dataset(task, episodes, cfg, seed, directory)
    if manifest["expert_warning"]:
        progress.info(manifest["expert_warning"])
    return manifest


def episodes_to_transitions(episodes: list[Episode], ids: list[int] | None = None) -> Transitions:
    """Flatten episodes into one ``Transitions`` table (in memory, without Minari)."""
    ids = range(len(episodes)) if ids is None else ids
    return Transitions.concatenate([Transitions.of_episode(e.observations, e.actions, e.rewards, e.terminations,
                                                           e.truncations, i, e.expert)
                                    for i, e in ((i, episodes[i]) for i in ids)])


# ----------------------------------------------------------------------------- batching


def permutation_batches(n: int, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """One epoch: a random permutation of ``range(n)`` cut into batches (the last one dropped if short)."""
    order = rng.permutation(n)
    count = max(n // batch_size, 1)
    return [order[i * batch_size:(i + 1) * batch_size] for i in range(count)]
