"""TD3 throughput on this machine: SB3 TD3 (one process, two side by side) vs our single and batched agents.

Every configuration runs the full training loop (environment steps + one TD3 update per step) with the
same hyperparameters (2x256 networks, batch 256, policy delay 2) on MetaWorld tasks, after a warm-up
that fills the buffer. Configurations are interleaved and repeated; the table gives medians and the
ratios to one SB3 process measured in the same run.

    python benchmarks/td3_throughput.py                    # a few minutes
    python benchmarks/td3_throughput.py --agents 1,3,6,21 --steps 300 --repeats 3 --precision fp32,bf16
    python benchmarks/td3_throughput.py --breakdown --agents 1,21 --precision fp32,bf16 --steps 40
    python benchmarks/td3_throughput.py --agents 21 --parallel 21 --threads 1   # + two trainers side by side
    python benchmarks/td3_throughput.py --no-sb3 --size demo --agents 14,21 --env-workers 1,2 --threads 1

``--env-workers 1,2`` times each K with its environments in this process (1) and in W worker processes
(``rl.env_workers``), same run, interleaved; the table adds the wall ms per step of the environment step (acting,
stepping, buffer add) and of the update. ``--size demo`` uses the demo preset's networks, batch and episodes
(2x128, batch 128, 200-step episodes) instead of the paper's (2x256, batch 256, 500 steps).

``--overlap off,on`` times the trainer's own loop (``BatchedTrainer.step_and_update``) instead, with
``rl.overlap_env_update`` off and on, interleaved (the next step's acting and environment step start before the
updates that leave the actor alone, so env workers step while this process updates):

    python benchmarks/td3_throughput.py --no-sb3 --agents 21 --env-workers 1,2 --overlap off,on --threads 1

``--updates-only`` times the TD3 update alone (no environments: a replay table of random rows) along each of the
``--update-paths``: ``today`` (each agent's numpy generator draws its indices and noise on the host, then
``BatchedTD3.update``), ``device-sampling`` (the draws on the device, ``rl.device_sampling``, then the same update),
``compile`` and ``cudagraph`` (``rl.update_graph``, with device draws inside the graph), ``sale`` (the sale method's
whole update, host draws), ``sale-encoder`` (its extra encoder step alone, on the same host-drawn minibatch) and
``sale-compile`` (sale's whole update under ``rl.update_graph = compile``, device draws),
``frozen`` (a pretrained method's update: TD3 reading frozen encoders, theta^0 at the representation section's
sizes, Algorithm 2), ``decoupled`` (``rl.encoder_training = decoupled``: the same agents' whole update, host draws)
and ``decoupled-encoder`` (its extra encoder step alone: one Adam step on eq 1-8 of the minibatch and its replay
pairs).
Compiling or recording happens in the untimed first calls and is reported as setup seconds.

    python benchmarks/td3_throughput.py --updates-only --agents 21 --update-paths today,device-sampling,compile
    python benchmarks/td3_throughput.py --updates-only --agents 5 --update-paths \
        today,sale-encoder,sale,frozen,decoupled-encoder,decoupled --threads 1

``--breakdown`` splits one step's CPU time (``time.process_time``, so other processes on a shared machine
do not count) into the environment step, the minibatch draw and the phases of ``BatchedTD3.update``, and
compares the update with the matmul floor: the same matmul shapes run alone in the same process.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import statistics
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

TASKS = ("reach-v3", "drawer-close-v3", "drawer-open-v3", "window-open-v3", "door-open-v3",
         "button-press-topdown-v3", "window-close-v3")
WARMUP = 300


def _sb3_model(seed: int):
    from stable_baselines3 import TD3
    from stable_baselines3.common.noise import NormalActionNoise

    from fdrl.envs import make_env

    model = TD3("MlpPolicy", make_env(TASKS[seed % len(TASKS)], seed), learning_rate=3e-4, buffer_size=100_000,
                learning_starts=WARMUP, batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1,
                policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
                action_noise=NormalActionNoise(np.zeros(4), 0.2 * np.ones(4)), policy_kwargs={"net_arch": [256, 256]},
                seed=seed, device="cpu")
    model.learn(total_timesteps=WARMUP + 20)
    return model


class Sample(NamedTuple):
    """One timed window: agent-steps per wall second and per CPU second of the processes doing them, CPU ms
    per update per agent (ours only). On a shared machine the CPU-time figures do not count other processes."""

    rate: float
    cpu_rate: float
    update_ms: float = float("nan")
    env_wall_ms: float = float("nan")
    update_wall_ms: float = float("nan")


def _time_sb3(model, steps: int) -> tuple[float, float]:
    """(wall, CPU) seconds of ``steps`` SB3 training steps."""
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return time.perf_counter() - start, time.process_time() - cpu


def sb3_sample(model, steps: int) -> Sample:
    wall, cpu = _time_sb3(model, steps)
    return Sample(steps / wall, steps / cpu)


def _sb3_worker(args: tuple[int, int, int]) -> tuple[float, float]:
    steps, threads, seed = args
    torch.set_num_threads(threads)
    return _time_sb3(_sb3_model(seed), steps)


def sb3_parallel(processes: int, steps: int, threads: int) -> Sample:
    """``processes`` SB3 runs side by side (each timed after its warm-up): aggregate agent-steps per second."""
    with mp.get_context("spawn").Pool(processes) as pool:
        times = pool.map(_sb3_worker, [(steps, threads, seed) for seed in range(processes)])
    return Sample(sum(steps / wall for wall, _ in times), processes * steps / sum(cpu for _, cpu in times))


SIZES = {"paper": ([], 500), "demo": (["rl.hidden=128,128", "rl.batch_size=128"], 200)}
"""--size: config overrides and episode length (the demo preset's networks, batch and episodes, or the paper's)."""


def our_trainer(agents: int, precision: str, env_workers: int = 1, size: str = "paper", device: str = "cpu"):
    """Our batched trainer with ``agents`` agents on the tasks in turn, its buffer warmed up; close it when done."""
    from fdrl.config import load_config
    from fdrl.rl.td3 import BatchedTD3
    from fdrl.rl.train import AgentSpec, BatchedTrainer

    overrides, episode_steps = SIZES[size]
    cfg = load_config(None, ["rl.total_steps=100000", f"rl.learning_starts={WARMUP}", f"rl.precision={precision}",
                             "rl.eval_every=100000", f"rl.env_workers={env_workers}", *overrides])
    specs = [AgentSpec("raw", TASKS[k % len(TASKS)], 0, k, Path("/nonexistent")) for k in range(agents)]
    td3 = BatchedTD3([a.seed for a in specs], cfg.rl, None, device)
    trainer = BatchedTrainer(specs, cfg.rl, td3, episode_steps, None)
    for _ in range(WARMUP + 20):
        trainer.env_step()
        if trainer.step > WARMUP:
            trainer.gradient_step()
    return trainer


def _ours_worker(args: tuple[int, str, int, int]) -> Sample:
    agents, precision, steps, threads = args
    torch.set_num_threads(threads)
    return time_ours(our_trainer(agents, precision), steps)


def ours_parallel(processes: int, agents: int, precision: str, steps: int, threads: int) -> Sample:
    """``processes`` of our trainers of ``agents`` agents side by side (e.g. two methods of a run at once):
    aggregate agent-steps per second, as ``sb3_parallel`` for SB3."""
    with mp.get_context("spawn").Pool(processes) as pool:
        samples = pool.map(_ours_worker, [(agents, precision, steps, threads)] * processes)
    work = agents * steps
    return Sample(sum(s.rate for s in samples), processes * work / sum(work / s.cpu_rate for s in samples),
                  statistics.mean(s.update_ms for s in samples))


def time_ours(trainer, steps: int) -> Sample:
    """``steps`` steps of the full loop (env step + update) of every agent."""
    update_cpu, env_wall, update_wall = 0.0, 0.0, 0.0
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        t0 = time.perf_counter()
        trainer.env_step()
        t, t1 = time.process_time(), time.perf_counter()
        trainer.gradient_step()
        update_cpu += time.process_time() - t
        if trainer.td3.device.type == "cuda":
            torch.cuda.synchronize()
        env_wall, update_wall = env_wall + t1 - t0, update_wall + time.perf_counter() - t1
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    agents = len(trainer.agents)
    return Sample(agents * steps / wall, agents * steps / cpu, 1e3 * update_cpu / (steps * agents),
                  1e3 * env_wall / steps, 1e3 * update_wall / steps)


def time_loop(trainer, steps: int, overlap: bool) -> Sample:
    """``steps`` steps of the trainer's own loop (``BatchedTrainer.step_and_update``) with ``rl.overlap_env_update`` =
    ``overlap``; CPU time is this process's (env workers' not counted), the env/update split is not measured."""
    trainer.cfg = dataclasses.replace(trainer.cfg, overlap_env_update=overlap)
    start, cpu = time.perf_counter(), time.process_time()
    end = trainer.step + steps
    while trainer.step < end:
        trainer.step_and_update(end)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    agents, nan = len(trainer.agents), float("nan")
    return Sample(agents * steps / wall, agents * steps / cpu, nan, nan, nan)


# ---------------------------------------------------------------------- --updates-only: the update's paths

UPDATE_PATHS = ("today", "device-sampling", "compile", "cudagraph", "sale", "sale-encoder", "sale-compile", "frozen",
                "decoupled", "decoupled-encoder")
HOST_DRAWN = ("today", "sale", "sale-encoder", "frozen", "decoupled", "decoupled-encoder")
"""The paths whose indices and noise each agent's numpy generator draws on the host."""


def updater(agents: int, path: str, device: str = "cpu", precision: str = "fp32", size: str = "paper",
            rows: int = 5000):
    """A callable doing one TD3 update of ``agents`` agents along ``path`` (``UPDATE_PATHS``) on a replay table
    of ``rows`` random transitions per agent: raw agents, sale's, or (``frozen``, ``decoupled*``) pretrained ones
    reading theta^0 of the representation section."""
    from fdrl.config import load_config
    from fdrl.representation.model import StackedRepresentation
    from fdrl.rl.buffer import StackedReplayBuffer
    from fdrl.rl.encoder_training import replay_representation_batch
    from fdrl.rl.graph import GraphedUpdate
    from fdrl.rl.sampling import agent_keys, draws
    from fdrl.rl.td3 import BatchedTD3

    mode = path.removeprefix("sale-")  # sale-compile: sale's update under rl.update_graph = compile
    graph = mode if mode in ("compile", "cudagraph") else "off"
    config = load_config(None, [f"rl.precision={precision}", f"rl.update_graph={graph}", *SIZES[size][0]])
    cfg, seeds = config.rl, list(range(agents))
    B, decoupled = cfg.batch_size, path.startswith("decoupled")
    representation = (StackedRepresentation.from_seeds(seeds, config.representation).freeze().to(device)
                      if path == "frozen" or decoupled else None)
    td3 = BatchedTD3(seeds, cfg, representation, device, sale=path.startswith("sale"),
                     decoupled=config.representation if decoupled else None)
    buffer = StackedReplayBuffer(agents, rows, 39, 4, device)
    buffer.table.normal_()
    buffer.size = buffer.position = rows
    if path in HOST_DRAWN:
        rngs = [np.random.default_rng(s) for s in seeds]

        def step():
            indices = np.stack([rng.integers(0, buffer.size, B) for rng in rngs])
            noise = np.stack([rng.standard_normal((B, 4), dtype=np.float32) for rng in rngs])
            batch = buffer.sample(indices)
            pairs = (replay_representation_batch(buffer, batch, rngs, config.representation.pair_sampling)
                     if decoupled else None)
            if path == "sale-encoder":  # sale's extra step alone (its encoders' Adam step on the minibatch)
                td3.sale.step(batch)
                return
            if path == "decoupled-encoder":  # decoupled's extra step alone (eq 1-8 on the minibatch and its pairs)
                td3.decoupled.step(pairs)
                return
            td3.update(batch, torch.as_tensor(noise * np.float32(cfg.target_noise), device=device), pairs)
    elif path == "device-sampling":
        keys, size_t = agent_keys(seeds, device), torch.tensor(rows, device=device)

        def step():
            counter = torch.full((), td3.updates, dtype=torch.int64, device=device)
            indices, noise = draws(keys, counter, size_t, B, 4, cfg.target_noise)
            td3.update(buffer.sample(indices), noise)
    else:
        step = GraphedUpdate(td3, buffer, graph, True, seeds)
    return step


def time_updates(step, updates: int, device: str) -> float:
    """Wall ms per update of ``updates`` calls of ``step`` (an even number: critic-only and actor updates alike)."""
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)
    sync()
    start = time.perf_counter()
    for _ in range(updates):
        step()
    sync()
    return 1e3 * (time.perf_counter() - start) / updates


def updates_only(agents: list[int], paths: list[str], device: str, precision: str, size: str, updates: int,
                 repeats: int) -> list[dict]:
    """Per (K, path): median wall ms per update over ``repeats`` interleaved windows, agent-updates/s, and the
    seconds of the first 4 calls (compiling or recording the graphs)."""
    runs = []
    for k in agents:
        for path in paths:
            start = time.perf_counter()
            step = updater(k, path, device, precision, size)
            time_updates(step, 4, device)  # both variants compiled / recorded, caches warm
            runs.append((k, path, step, time.perf_counter() - start, []))
    for _ in range(repeats):
        for _k, _path, step, _, samples in runs:
            samples.append(time_updates(step, updates, device))
    return [{"agents": k, "path": path, "ms_per_update": round(statistics.median(ms), 3),
             "agent_updates_per_s": round(k * 1e3 / statistics.median(ms), 1), "setup_s": round(setup, 1),
             "windows_ms": [round(x, 3) for x in ms]} for k, path, _, setup, ms in runs]


# ---------------------------------------------------------------------- --breakdown: where one step's time goes

def matmul_shapes(agents: int, batch: int = 256, hidden: int = 256) -> list[tuple[int, int, int, int, float]]:
    """(batch count, m, k, n, calls per step) of every matmul of one TD3 update of ``agents`` raw-state agents.

    Forward of an MLP layer ``in -> out``: [B, in] x [in, out]; backward: dW = x^T g ([in, B] x [B, out]) and,
    except for a first layer, dx = g W^T ([B, out] x [out, in]). The actor update runs every 2nd step.
    """
    actor, critic = [39, hidden, hidden, 4], [43, hidden, hidden, 1]

    def forward(n: int, sizes: list[int], calls: float):
        return [(n, batch, i, o, calls) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]

    def backward(n: int, sizes: list[int], calls: float, weights: bool = True):
        out = []
        for layer, (i, o) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            out += [(n, i, batch, o, calls)] if weights else []
            out += [(n, batch, o, i, calls)] if layer > 0 or not weights else []
        return out

    K, K2 = agents, 2 * agents
    return (forward(K, actor, 1) + forward(K2, critic, 1)  # TD target: actor' and both critics'
            + forward(K2, critic, 1) + backward(K2, critic, 1)  # critic loss
            + forward(K, actor, .5) + forward(K, critic, .5) + backward(K, critic, .5, weights=False)  # -Q1(s, pi(s))
            + backward(K, actor, .5))


def matmul_floor_ms(agents: int, dtype: torch.dtype, repeats: int = 5) -> tuple[float, float]:
    """(CPU ms, GFLOP) of the update's matmuls alone: contiguous operands, preallocated outputs, no autograd."""
    ops = [(torch.randn(n, m, k).to(dtype), torch.randn(n, k, o).to(dtype), torch.empty(n, m, o, dtype=dtype), c)
           for n, m, k, o, c in matmul_shapes(agents)]
    best = float("inf")
    for _ in range(repeats):
        total = 0.0
        for a, b, out, calls in ops:
            start = time.process_time()
            torch.bmm(a, b, out=out)
            total += calls * (time.process_time() - start)
        best = min(best, total)
    return 1e3 * best, sum(2 * n * m * k * o * c for n, m, k, o, c in matmul_shapes(agents)) / 1e9


def set_precision(td3, precision: str) -> None:
    """Switch a trainer's ``rl.precision`` in place (fp32 or bf16: the autocast of its updates)."""
    td3.cfg.precision = td3.precision = precision


def step_phases(trainer) -> dict[str, float]:
    """CPU seconds of each phase of one training-loop step (env step + the phases of ``BatchedTD3.update_step``)."""
    from fdrl.rl.td3 import polyak_update

    td3, times = trainer.td3, {}
    start = time.process_time()

    def lap(name: str) -> None:
        nonlocal start
        now = time.process_time()
        times[name] = times.get(name, 0.0) + now - start
        start = now

    trainer.env_step()
    lap("env step (incl. acting, buffer add)")
    batch, noise = trainer.sample_minibatch()
    lap("minibatch + noise draw")
    critic_loss, z = td3.critic_loss(batch, noise)
    lap("critic fwd (target + online)")
    td3.critic_optimizer.zero_grad()
    critic_loss.sum().backward(inputs=td3.critic_params)
    lap("critic bwd")
    td3.critic_optimizer.step()
    lap("Adam")
    td3.updates += 1
    if td3.updates % td3.cfg.policy_delay == 0:
        actor_loss, _ = td3.actor_loss(batch.observations, z)
        lap("actor fwd")
        td3.actor_optimizer.zero_grad()
        actor_loss.sum().backward(inputs=td3.actor_params)
        lap("actor bwd")
        td3.actor_optimizer.step()
        lap("Adam")
        polyak_update(td3.actor_params, list(td3.actor_target.parameters()), td3.cfg.tau)
        polyak_update(td3.critic_params, list(td3.critic_target.parameters()), td3.cfg.tau)
        lap("Polyak")
    return times


def print_breakdown(trainer, steps: int, repeats: int) -> None:
    """Mean CPU ms per step of each phase, next to the matmul floor and to the alternatives we replaced."""
    K, precision = len(trainer.agents), trainer.td3.cfg.precision
    totals: dict[str, float] = {}
    for _ in range(steps):
        for name, seconds in step_phases(trainer).items():
            totals[name] = totals.get(name, 0.0) + seconds
    acting = time.process_time()
    for _ in range(steps):
        trainer._actions()
    acting = time.process_time() - acting
    step_ms = 1e3 * sum(totals.values()) / steps
    update_ms = step_ms - 1e3 * totals["env step (incl. acting, buffer add)"] / steps
    floor_ms, gflop = matmul_floor_ms(K, torch.bfloat16 if precision == "bf16" else torch.float32, repeats)
    print(f"\nK={K} {precision}: {step_ms:.2f} CPU ms per step, {update_ms / K:.2f} per update per agent; matmul floor "
          f"{floor_ms / K:.2f} ms per agent ({gflop / K:.3f} GFLOP, {gflop / floor_ms * 1e3:.0f} GFLOP/s): "
          f"update / floor = {update_ms / floor_ms:.2f}; load average {os.getloadavg()[0]:.2f}")
    for name, seconds in totals.items():
        print(f"  {name:36s} {1e3 * seconds / steps:8.3f} ms  {100 * seconds / steps / step_ms * 1e3:5.1f}%")
    print(f"  {'(of the env step: acting)':36s} {1e3 * acting / steps:8.3f} ms")
    for name, ms in replaced_alternatives(trainer, repeats).items():
        print(f"  {name:60s} {ms:8.3f} ms")


def replaced_alternatives(trainer, repeats: int) -> dict[str, float]:
    """CPU ms per call of what we replaced vs what we use, measured now: Adam, minibatch gather."""
    from fdrl.rl.buffer import FIELDS, Batch

    td3, buffer, out = trainer.td3, trainer.buffer, {}
    grads = [torch.randn_like(p) * 1e-3 for p in td3.critic_params]
    adams = {}
    for option in ("fused", "foreach"):
        params = [p.detach().clone().requires_grad_() for p in td3.critic_params]
        adams[option] = (params, torch.optim.Adam(params, lr=td3.cfg.learning_rate, **{option: True}))

    def torch_adam(option: str) -> None:
        params, adam = adams[option]
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        adam.step()

    indices = np.stack([rng.integers(0, buffer.size, trainer.cfg.batch_size) for rng in trainer.rngs])
    rows = torch.arange(len(trainer.agents))[:, None]
    idx = torch.as_tensor(indices)
    candidates = {"critic Adam: torch.optim.Adam(foreach=True).step": lambda: torch_adam("foreach"),
                  "critic Adam: torch.optim.Adam(fused=True).step (used)": lambda: torch_adam("fused"),
                  "minibatch: one gather per field": lambda: Batch(*(buffer.data[k][rows, idx] for k in FIELDS)),
                  "minibatch: one index_select of the table (used)": lambda: buffer.sample(indices)}
    for name, fn in candidates.items():
        fn()
        start = time.process_time()
        for _ in range(10 * repeats):
            fn()
        out[name] = 1e3 * (time.process_time() - start) / (10 * repeats)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="1,3,6,21", help="batch sizes K of our trainer")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--precision", default="fp32", help="comma list of fp32, bf16")
    parser.add_argument("--updates-only", action="store_true", help="instead: the update alone along --update-paths")
    parser.add_argument("--update-paths", default="today,device-sampling,compile",
                        help=f"comma list of {', '.join(UPDATE_PATHS)}")
    parser.add_argument("--breakdown", action="store_true",
                        help="instead: CPU time per phase of one step, and the matmul floor of the same shapes")
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--env-workers", default="1", help="comma list of rl.env_workers per K (1 = in process)")
    parser.add_argument("--overlap", default="", help="comma list of off, on: time the trainer's own loop with "
                        "rl.overlap_env_update off/on (no env/update split); empty = the split loop")
    parser.add_argument("--size", default="paper", choices=sorted(SIZES), help="networks, batch and episode length")
    parser.add_argument("--device", default="cpu", help="torch device of our trainers (cpu or cuda)")
    parser.add_argument("--parallel", default="", help="comma list of K: also two of our K-agent trainers side by "
                        "side (processes), for each precision")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    if args.updates_only:
        rows = updates_only([int(x) for x in args.agents.split(",")], args.update_paths.split(","), args.device,
                            args.precision.split(",")[0], args.size, args.steps, args.repeats)
        print(f"device={args.device}, threads={args.threads}, {args.size} sizes, {args.steps} timed updates, median of "
              f"{args.repeats} interleaved windows, load average {os.getloadavg()[0]:.2f} at the end")
        base = {r["agents"]: r["ms_per_update"] for r in rows if r["path"] == rows[0]["path"]}
        print(f"{'K':>4s} {'path':16s} {'ms/update':>10s} {'x ' + rows[0]['path']:>16s} {'agent-updates/s':>16s} "
              f"{'setup s':>8s}  windows (ms)")
        for r in rows:
            print(f"{r['agents']:4d} {r['path']:16s} {r['ms_per_update']:10.2f} "
                  f"{base[r['agents']] / r['ms_per_update']:16.2f} {r['agent_updates_per_s']:16.1f} "
                  f"{r['setup_s']:8.1f}  {r['windows_ms']}")
        return
    if args.breakdown:
        for k in (int(x) for x in args.agents.split(",")):
            trainer = our_trainer(k, "fp32")
            for precision in args.precision.split(","):
                set_precision(trainer.td3, precision)
                print_breakdown(trainer, args.steps, args.repeats)
        return
    configs: list[tuple[str, object]] = []
    if not args.no_sb3:
        sb3 = _sb3_model(0)
        configs += [("SB3 TD3, 1 process", lambda: sb3_sample(sb3, args.steps)),
                    ("SB3 TD3, 2 processes", lambda: sb3_parallel(2, args.steps, max(1, args.threads // 2)))]
    opened = []
    for k in (int(x) for x in args.agents.split(",")):
        for w in (int(x) for x in args.env_workers.split(",")):
            trainer = our_trainer(k, "fp32", w, args.size, args.device)
            opened.append(trainer)
            where = "" if args.env_workers == "1" else (" in-process" if w <= 1 else f" W={trainer.envs.workers}")
            for precision in args.precision.split(","):  # one trainer per (K, W); precision switched per window
                for overlap in args.overlap.split(",") if args.overlap else [""]:
                    def window(t=trainer, p=precision, o=overlap):
                        set_precision(t.td3, p)
                        return time_loop(t, args.steps, o == "on") if o else time_ours(t, args.steps)
                    label = f" overlap {overlap}" if overlap else ""
                    configs.append((f"ours K={k} {precision}{where}{label}", window))
    for k in (int(x) for x in args.parallel.split(",") if x):
        for precision in args.precision.split(","):
            configs.append((f"ours 2 x K={k} {precision}",
                            lambda k=k, p=precision: ours_parallel(2, k, p, args.steps, max(1, args.threads // 2))))
    samples: dict[str, list[Sample]] = {name: [] for name, _ in configs}
    try:
        for _ in range(args.repeats):  # interleaved, so load changes on the shared machine hit every row alike
            for name, fn in configs:
                samples[name].append(fn())
    finally:
        for trainer in opened:
            trainer.close()

    def median(name: str, field: str) -> float:
        return statistics.median(getattr(x, field) for x in samples[name])

    first = configs[0][0]
    base, cpu_base = (median(first, "rate"), median(first, "cpu_rate")) if not args.no_sb3 else (float("nan"),) * 2
    print(f"threads={args.threads}, {args.steps} timed steps, median of {args.repeats} (min-max), "
          f"load average {os.getloadavg()[0]:.2f} at the end")
    print(f"{'configuration':30s} {'agent-steps/s':>22s} {'x SB3':>6s} {'per CPU-s':>10s} {'x SB3':>6s} "
          f"{'CPU ms/update/agent':>20s} {'env ms/step':>12s} {'update ms/step':>15s}")
    for name, _ in configs:
        rates = [x.rate for x in samples[name]]
        rate, cpu_rate = median(name, "rate"), median(name, "cpu_rate")
        print(f"{name:30s} {rate:8.1f} ({min(rates):5.1f}-{max(rates):5.1f}) {rate / base:6.2f} {cpu_rate:10.1f} "
              f"{cpu_rate / cpu_base:6.2f} {median(name, 'update_ms'):20.2f} {median(name, 'env_wall_ms'):12.2f} "
              f"{median(name, 'update_wall_ms'):15.2f}")

if __name__ == "__main__":
    main()
