"""Why is drawer-open-v3 not learnt? Measurements of its reward, success signal and exploration (issue 13).

Subcommands, each printing markdown tables (docs/experiments/drawer-open-2026-12-15.md quotes them):

- ``expert``: the scripted expert's path on drawer-open, drawer-close and window-open: reward per step, its
  components (MetaWorld v3 info dict), the step where success triggers, the 500-step return; beside it the
  return of a "reach and hold" policy that parks the open gripper on the object's handle point and never
  moves it (the reward's local optimum if caging alone pays).
- ``explore``: episodes under uniform-random actions (TD3's warm-up) and under N(0, 0.2^2) noise around
  zero, around "reach and hold" and around the expert: min gripper-to-object distance, contact with the
  task's objects, how far the object moves, success and return.
- ``embed``: do the committed study encoders' z(s) separate near-handle / drawer-moved states from the
  others? Linear probes (least squares, held-out episodes) of z(s) vs the raw observation.
- ``td3``: an exploratory short raw-TD3 run (one seed): K agents in one batched trainer whose replay buffers
  are pre-filled with different offline rows (e.g. the client's expert episodes vs random ones).

    python docs/experiments/scripts/drawer_open_probe.py expert --episodes 10
    python docs/experiments/scripts/drawer_open_probe.py explore --episodes 30
    python docs/experiments/scripts/drawer_open_probe.py embed --pretrain results/table2/pretrain
    python docs/experiments/scripts/drawer_open_probe.py td3 --steps 30000 --out runs/drawer_probe
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fdrl.envs import ACTION_DIM, EPISODE_STEPS, expert_policy, make_env

TASKS = ("drawer-open-v3", "drawer-close-v3", "window-open-v3")
GRIPPER_BODIES = {"hand", "leftclaw", "leftpad", "rightclaw", "rightpad"}
SCENE_BODIES = {"world", "tablelink", "pedestal", "pedestal_feet", "torso", "head", "screen", "controller_box",
                "mocap", "RetainingWall"}
NEAR = (0.05, 0.10)  # gripper-to-object distance thresholds (m) reported as "near"
Policy = Callable[[np.ndarray], np.ndarray]


def _move(obs: np.ndarray, target: np.ndarray, pull: bool = False) -> np.ndarray:
    """P-control of the hand (obs[0:3]) to ``target`` (gain 10, clipped), gripper open; ``pull``: y = -1."""
    action = np.zeros(ACTION_DIM, np.float32)
    action[:3] = np.clip(10.0 * (target - obs[:3]), -1.0, 1.0)
    if pull:
        action[1] = -1.0
    action[3] = -1.0
    return action


def reach_and_hold(obs: np.ndarray) -> np.ndarray:
    """Move the hand onto the object's point (obs[4:7]) by the straight line and stay: what caging pays for."""
    return _move(obs, obs[4:7])


def reach_then_pull(obs: np.ndarray) -> np.ndarray:
    """``reach_and_hold``, then full -y (towards the robot, the drawer's opening direction) within 3 cm."""
    return _move(obs, obs[4:7], pull=bool(np.linalg.norm(obs[:3] - obs[4:7]) < 0.03))


def _from_above(obs: np.ndarray, pull: bool) -> np.ndarray:
    """The expert's order (metaworld's drawer-open policy) with ``_move``'s gain: 10 cm above the handle, down to
    2 cm below its point, then (``pull``) full -y."""
    hand, handle = obs[:3], obs[4:7] + np.array([0.0, 0.0, -0.02])
    if np.linalg.norm(hand[:2] - handle[:2]) > 0.02:
        return _move(obs, handle + np.array([0.0, 0.0, 0.1]))
    if abs(hand[2] - handle[2]) > 0.02:
        return _move(obs, handle)
    return _move(obs, handle, pull=pull)


def above_and_hold(obs: np.ndarray) -> np.ndarray:
    """Over the handle, down around it, and stay (the hooked position, not pulling)."""
    return _from_above(obs, pull=False)


def above_then_pull(obs: np.ndarray) -> np.ndarray:
    """Over the handle, down around it, then pull."""
    return _from_above(obs, pull=True)


APPROACHES: dict[str, Policy] = {"direct reach + hold": reach_and_hold, "direct reach + pull": reach_then_pull,
                                 "from above + hold": above_and_hold, "from above + pull": above_then_pull}


def zero_policy(obs: np.ndarray) -> np.ndarray:
    return np.zeros(ACTION_DIM, np.float32)


@dataclass
class Trace:
    """Per-step signals of one episode."""

    rewards: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    distance: list[float] = field(default_factory=list)  # |hand - object point|
    moved: list[float] = field(default_factory=list)  # |object point - its initial position|
    contact: list[bool] = field(default_factory=list)  # a gripper body touches a task object
    grasp_reward: list[float] = field(default_factory=list)
    in_place_reward: list[float] = field(default_factory=list)
    obj_to_target: list[float] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)

    def array(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name))

    @property
    def first_success(self) -> int | None:
        hits = np.flatnonzero(self.success)
        return int(hits[0]) + 1 if len(hits) else None


def object_contact(env) -> bool:
    """Whether any gripper body touches a body that is neither robot nor table (the task's objects)."""
    u = env.unwrapped
    model, data = u.model, u.data
    for c in data.contact[: data.ncon]:
        bodies = {model.body(model.geom_bodyid[c.geom1]).name, model.body(model.geom_bodyid[c.geom2]).name}
        robot = bodies & GRIPPER_BODIES
        others = {b for b in bodies - GRIPPER_BODIES if b not in SCENE_BODIES and not b.startswith("right_")}
        if robot and others:
            return True
    return False


def rollout(env, policy: Policy, noise: Callable[[], np.ndarray], steps: int = EPISODE_STEPS,
            keep_states: bool = False) -> Trace:
    """One episode of clip(policy(obs) + noise()) to truncation, recording the per-step signals."""
    obs, _ = env.reset()
    start = obs[4:7].copy()
    trace = Trace()
    for _ in range(steps):
        if keep_states:
            trace.states.append(obs.astype(np.float32))
        obs, reward, terminated, truncated, info = env.step(np.clip(policy(obs) + noise(), -1.0, 1.0))
        trace.rewards.append(float(reward))
        trace.success.append(bool(info["success"]))
        trace.distance.append(float(np.linalg.norm(obs[:3] - obs[4:7])))
        trace.moved.append(float(np.linalg.norm(obs[4:7] - start)))
        trace.contact.append(object_contact(env))
        trace.grasp_reward.append(float(info.get("grasp_reward", np.nan)))
        trace.in_place_reward.append(float(info.get("in_place_reward", np.nan)))
        trace.obj_to_target.append(float(info.get("obj_to_target", np.nan)))
        if terminated or truncated:
            break
    return trace


def fmt(x: float, digits: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


# ----------------------------------------------------------------------------- expert


def _phase_row(t: Trace, step: int) -> list[str]:
    i = step - 1
    return [str(step), fmt(t.rewards[i]), fmt(t.grasp_reward[i], 3), fmt(t.in_place_reward[i], 3),
            fmt(t.distance[i], 3), fmt(t.moved[i], 3), fmt(t.obj_to_target[i], 3),
            "yes" if t.contact[i] else "", "yes" if t.success[i] else ""]


def cmd_expert(args) -> None:
    rows, phases = [], []
    for task in TASKS:
        env = make_env(task, args.seed)
        expert = expert_policy(task)
        none = lambda: 0.0  # noqa: E731
        experts = [rollout(env, expert, none) for _ in range(args.episodes)]
        holds = [rollout(env, reach_and_hold, none) for _ in range(args.episodes)]
        first = [t.first_success for t in experts]
        hits = [f for f in first if f is not None]
        ret_e = np.mean([t.array("rewards").sum() for t in experts])
        ret_h = np.mean([t.array("rewards").sum() for t in holds])
        r0 = np.mean([t.rewards[0] for t in experts])
        at_success = np.mean([t.rewards[f - 1] for t, f in zip(experts, first, strict=True) if f is not None])
        after = np.mean([np.mean(t.rewards[f:]) for t, f in zip(experts, first, strict=True) if f is not None])
        hold_tail = np.mean([np.mean(t.rewards[-100:]) for t in holds])
        hold_success = np.mean([any(t.success) for t in holds]) * 100
        hold_moved = np.mean([t.array("moved").max() for t in holds])
        expert_moved = np.mean([t.array("moved").max() for t in experts])
        rows.append([task, f"{100 * len(hits) / len(first):.0f}", f"{np.median(hits):.0f} ({min(hits)}-{max(hits)})",
                     fmt(r0), fmt(at_success), fmt(after), fmt(ret_e, 0), fmt(expert_moved, 3),
                     fmt(hold_tail), fmt(ret_h, 0), fmt(hold_moved, 3), f"{hold_success:.0f}"])
        if task == "drawer-open-v3":
            t = experts[0]
            steps = {1, 10, 25, 40, 50, 60, 70, 75, 80, 85, 100, 150, 300, 500} | {t.first_success or 1}
            phases = [_phase_row(t, s) for s in sorted(steps) if s <= len(t.rewards)]
            hold_phase = [_phase_row(holds[0], s) for s in (10, 25, 50, 100, 500)]
        env.close()
    print(f"## Expert vs reach-and-hold, {args.episodes} episodes per task (goal variations of seed {args.seed})\n")
    print(table(["task", "expert success %", "first success step median (min-max)", "r(step 1)", "r at success",
                 "mean r after success", "expert return (500 steps)", "object moved (m)", "hold: mean r last 100",
                 "hold return", "hold: object moved (m)", "hold success %"], rows))
    header = ["step", "reward", "grasp_reward (caging)", "in_place_reward (opening)", "dist(hand, handle) (m)",
              "handle moved (m)", "obj_to_target (m)", "contact", "success"]
    print("\n## drawer-open-v3: one expert episode, step by step\n")
    print(table(header, phases))
    print("\n## drawer-open-v3: one reach-and-hold episode\n")
    print(table(header, hold_phase))
    print(f"\n## drawer-open-v3: scripted approaches to the handle, {args.episodes} episodes each\n")
    print(table(["policy", "return", "mean r, last 100 steps", "caging, last 100", "opening, last 100",
                 "drawer moved (m)", "success %", "hand - handle at step 100 (m)", "gripper opening obs[3]"],
                _approach_rows(args)))


def _approach_rows(args) -> list[list[str]]:
    env = make_env("drawer-open-v3", args.seed)
    rows = []
    for name, policy in {"expert": expert_policy("drawer-open-v3"), **APPROACHES}.items():
        traces = [rollout(env, policy, lambda: 0.0, keep_states=True) for _ in range(args.episodes)]
        offset = np.mean([t.states[100][:3] - t.states[100][4:7] for t in traces], axis=0)
        rows.append([name, fmt(np.mean([t.array("rewards").sum() for t in traces]), 0),
                     fmt(np.mean([t.array("rewards")[-100:].mean() for t in traces])),
                     fmt(np.mean([t.array("grasp_reward")[-100:].mean() for t in traces]), 3),
                     fmt(np.mean([t.array("in_place_reward")[-100:].mean() for t in traces]), 3),
                     fmt(np.mean([t.array("moved").max() for t in traces]), 3),
                     f"{100 * np.mean([any(t.success) for t in traces]):.0f}",
                     " ".join(f"{x:+.3f}" for x in offset),
                     fmt(np.mean([t.states[100][3] for t in traces]))])
    env.close()
    return rows


# ----------------------------------------------------------------------------- exploration


def cmd_explore(args) -> None:
    rng = np.random.default_rng(args.seed)
    schemes: dict[str, tuple[Policy | None, Callable[[], np.ndarray]]] = {
        "uniform U(-1,1) (warm-up)": (zero_policy, lambda: rng.uniform(-1.0, 1.0, ACTION_DIM)),
        "N(0, 0.2) around zero": (zero_policy, lambda: rng.normal(0.0, 0.2, ACTION_DIM)),
        "N(0, 0.2) around reach-and-hold": (reach_and_hold, lambda: rng.normal(0.0, 0.2, ACTION_DIM)),
        "N(0, 0.2) around expert": (None, lambda: rng.normal(0.0, 0.2, ACTION_DIM)),
    }
    drawer_open_only = {
        "N(0, 0.5) around reach-and-hold": (reach_and_hold, lambda: rng.normal(0.0, 0.5, ACTION_DIM)),
        "U(-1,1) around reach-and-hold": (reach_and_hold, lambda: rng.uniform(-1.0, 1.0, ACTION_DIM)),
        "N(0, 0.2) around from-above-and-hold": (above_and_hold, lambda: rng.normal(0.0, 0.2, ACTION_DIM)),
    }
    rows = []
    for task in args.tasks.split(","):
        env = make_env(task, args.seed)
        expert = expert_policy(task)
        for name, (policy, noise) in {**schemes, **(drawer_open_only if task == "drawer-open-v3" else {})}.items():
            traces = [rollout(env, policy or expert, noise) for _ in range(args.episodes)]
            dmin = np.array([t.array("distance").min() for t in traces])
            moved = np.array([t.array("moved").max() for t in traces])
            contact_steps = np.array([t.array("contact").mean() for t in traces])
            rows.append([task, name, fmt(np.median(dmin), 3), f"{fmt(np.percentile(dmin, 10), 3)}",
                         *[f"{100 * np.mean(dmin < d):.0f}" for d in NEAR],
                         f"{100 * np.mean(contact_steps > 0):.0f}", f"{100 * contact_steps.mean():.1f}",
                         fmt(np.median(moved), 3), fmt(moved.max(), 3), f"{100 * np.mean(moved > 0.02):.0f}",
                         f"{100 * np.mean([any(t.success) for t in traces]):.0f}",
                         fmt(np.mean([t.array('rewards').sum() for t in traces]), 0)])
        env.close()
    print(f"## Exploration: {args.episodes} episodes of 500 steps per scheme and task (seed {args.seed})\n")
    print(table(["task", "actions", "min dist(hand, object) median (m)", "10th pct (m)",
                 *[f"% episodes < {d:g} m" for d in NEAR], "% episodes with object contact", "% steps in contact",
                 "object moved median (m)", "max (m)", "% episodes moved > 2 cm", "success %", "mean return"], rows))


# ----------------------------------------------------------------------------- embeddings


def _labelled_states(task: str, seed: int, episodes: int):
    """States of ``episodes`` episodes of each of: random, reach-and-hold + N(0, 0.2), from-above-and-hold +
    N(0, 0.2), expert + N(0, 0.3); with each state's group index (that order), step and episode index."""
    rng = np.random.default_rng(seed)
    env = make_env(task, seed)
    groups = [(zero_policy, lambda: rng.uniform(-1.0, 1.0, ACTION_DIM)),
              (reach_and_hold, lambda: rng.normal(0.0, 0.2, ACTION_DIM)),
              (above_and_hold, lambda: rng.normal(0.0, 0.2, ACTION_DIM)),
              (expert_policy(task), lambda: rng.normal(0.0, 0.3, ACTION_DIM))]
    states, group, step, episode = [], [], [], []
    for g, (policy, noise) in enumerate(groups):
        for _ in range(episodes):
            s = np.stack(rollout(env, policy, noise, keep_states=True).states)
            states.append(s)
            group.append(np.full(len(s), g))
            step.append(np.arange(len(s)))
            episode.append(np.full(len(s), len(episode)))
    env.close()
    return np.concatenate(states), np.concatenate(group), np.concatenate(step), np.concatenate(episode)


def _probe(features: np.ndarray, target: np.ndarray, train: np.ndarray) -> float:
    """Held-out R^2 of least squares (with bias) from ``features`` to ``target``."""
    x = np.hstack([features, np.ones((len(features), 1))])
    w, *_ = np.linalg.lstsq(x[train], target[train], rcond=None)
    pred, y = x[~train] @ w, target[~train]
    return float(1.0 - np.sum((pred - y) ** 2) / np.sum((y - y.mean()) ** 2))


def _balanced_accuracy(features: np.ndarray, label: np.ndarray, train: np.ndarray) -> float:
    """Held-out balanced accuracy of a least-squares linear classifier (threshold 0.5) of ``label``."""
    x = np.hstack([features, np.ones((len(features), 1))])
    w, *_ = np.linalg.lstsq(x[train], label[train].astype(float), rcond=None)
    pred, y = (x[~train] @ w) > 0.5, label[~train]
    return float(0.5 * (np.mean(pred[y]) + np.mean(~pred[~y])))


def cmd_embed(args) -> None:
    import torch

    from fdrl.representation.model import load_representation

    task = "drawer-open-v3"
    states, group, step, episode = _labelled_states(task, args.seed, args.episodes)
    train = episode % 3 != 0  # hold out every third episode, whole
    dist = np.linalg.norm(states[:, :3] - states[:, 4:7], axis=1)
    near = dist < NEAR[0]
    moved = np.abs(states[:, 5] - states[step == 0][episode][:, 5])  # the handle's y travel from the episode start
    settled = (group == 1) | (group == 2)
    settled &= step >= 100  # hand parked at the handle: blocked in front (group 1) or hooked around it (group 2)
    rows = []

    def add(name: str, feats: np.ndarray) -> None:
        rows.append([name, str(feats.shape[1]), fmt(_balanced_accuracy(feats, near, train), 3),
                     fmt(_probe(feats, dist, train), 3), fmt(_probe(feats, moved, train), 3),
                     fmt(_balanced_accuracy(feats[settled], group[settled] == 2, train[settled]), 3)])

    add("raw observation s", states)
    add("hand - handle (3 numbers, hand-made)", states[:, :3] - states[:, 4:7])
    for method in args.methods.split(","):
        for path in sorted(Path(args.pretrain, method).glob(f"seed*/encoders/{task}.safetensors")):
            rep = load_representation([path])
            with torch.no_grad():
                z = rep.z(torch.as_tensor(states)[None])[0].numpy()
            add(f"z(s) {method}/{path.parts[-3]}", z)
            add(f"[s, z(s)] {method}/{path.parts[-3]}", np.hstack([states, z]))
    print(f"## Linear probes on {len(states)} drawer-open states ({4 * args.episodes} episodes: random, reach-and-hold "
          f"+ N(0,0.2), from-above-and-hold + N(0,0.2), expert + N(0,0.3); {100 * near.mean():.1f}% near the handle "
          f"< {NEAR[0]} m; every third episode held out)\n")
    print(table(["features", "dim", "near-handle balanced acc.", "R^2 of dist(hand, handle)", "R^2 of drawer opening",
                 "hooked vs blocked balanced acc."], rows))


# ----------------------------------------------------------------------------- exploratory TD3


PREFILLS = {"random": (1.0, 0.0), "mixed": (0.5, 0.5), "expert": (0.0, 1.0)}
"""Prefill kinds: fractions of uniform-random and noisy-expert episodes ("mixed" = a client's offline dataset)."""


def _offline_rows(task: str, seed: int, kind: str, episodes: int, noise_std: float) -> dict[str, np.ndarray]:
    """``episodes`` x 500 transitions collected as a client's offline data (``fdrl.data.collect_episodes``), with
    the random / expert mix of ``PREFILLS[kind]``."""
    from fdrl.config import CollectSection
    from fdrl.data import collect_episodes

    n_random = round(PREFILLS[kind][0] * episodes)
    cfg = CollectSection(random_episodes=n_random, expert_episodes=episodes - n_random, expert_action_noise=noise_std)
    parts = collect_episodes(task, cfg, seed)
    return {"observations": np.concatenate([p.observations[:-1] for p in parts]).astype(np.float32),
            "actions": np.concatenate([p.actions for p in parts]),
            "rewards": np.concatenate([p.rewards for p in parts]).astype(np.float32),
            "next_observations": np.concatenate([p.observations[1:] for p in parts]).astype(np.float32),
            "dones": np.concatenate([p.terminations for p in parts]).astype(np.float32),
            "success": np.array([p.success for p in parts])}


def cmd_td3(args) -> None:
    import torch

    from fdrl.config import load_config
    from fdrl.rl.td3 import BatchedTD3
    from fdrl.rl.train import AgentSpec, BatchedTrainer, agent_seed

    torch.set_num_threads(1)
    task = "drawer-open-v3"
    cfg = load_config(None, [f"rl.total_steps={args.steps}", *args.set])
    variants = args.prefill.split(",")  # one agent per prefill kind, the same RL seed
    unknown = set(variants) - set(PREFILLS)
    if unknown:
        raise SystemExit(f"unknown prefill {sorted(unknown)}; choose from {', '.join(PREFILLS)}")
    seed = agent_seed(cfg.run.seed, task, 0)
    agents = [AgentSpec("raw", task, 0, seed, args.out / v) for v in variants]
    td3 = BatchedTD3([a.seed for a in agents], cfg.rl, None, "cpu")
    rows = {v: _offline_rows(task, seed + 1, v, args.prefill_episodes, args.expert_noise)
            for v in variants}
    for v in variants:
        print(f"prefill {v}: {len(rows[v]['rewards'])} rows, {100 * rows[v]['success'].mean():.0f}% successful "
              f"episodes, mean reward {rows[v]['rewards'].mean():.2f}", flush=True)
    start = time.perf_counter()
    with BatchedTrainer(agents, cfg.rl, td3, cfg.run.episode_steps, None, cfg.rl.terminate_on_success) as trainer:
        for i in range(len(rows[variants[0]]["rewards"])):  # every agent's own offline row i, one add per row
            trainer.buffer.add(*(np.stack([rows[v][k][i] for v in variants])
                                 for k in ("observations", "actions", "rewards", "next_observations", "dones")))
        trainer.run()
    elapsed = time.perf_counter() - start
    out = ["| step | " + " | ".join(f"{v} success % (return)" for v in variants) + " |",
           "|---|" + "---|" * len(variants)]
    for i in range(len(trainer.results[0])):
        out.append(f"| {trainer.results[0][i][0]} | " + " | ".join(
            f"{trainer.results[k][i][1]:.0f} ({trainer.results[k][i][2]:.0f})" for k in range(len(variants))) + " |")
    print(f"## Exploratory raw TD3 on {task}, one seed ({seed}), {args.steps} steps after a prefill of "
          f"{args.prefill_episodes} episodes; overrides {args.set or 'none'}; {elapsed:.0f} s wall\n")
    print("\n".join(out))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("expert")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("explore")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", default=",".join(TASKS))
    p = sub.add_parser("embed")
    p.add_argument("--episodes", type=int, default=10, help="episodes per behaviour (three behaviours)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pretrain", type=Path, default=Path("results/table2/pretrain"))
    p.add_argument("--methods", default="fdrl,fedavg,centralized")
    p = sub.add_parser("td3")
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--prefill", default="random,mixed,expert", help="comma list of PREFILLS kinds, one agent each")
    p.add_argument("--prefill-episodes", type=int, default=20, help="episodes in every agent's prefill")
    p.add_argument("--expert-noise", type=float, default=0.3, help="std of the expert's action noise (collect's)")
    p.add_argument("--set", action="append", default=[], help="config override, e.g. rl.learning_starts=0")
    p.add_argument("--out", type=Path, default=Path("runs/drawer_probe"))
    args = parser.parse_args()
    {"expert": cmd_expert, "explore": cmd_explore, "embed": cmd_embed, "td3": cmd_td3}[args.command](args)


if __name__ == "__main__":
    main()
