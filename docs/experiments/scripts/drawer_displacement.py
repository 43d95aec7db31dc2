"""How far TD3's own exploration moved the drawer: per agent, episodes of its replay buffer by the largest handle
displacement from the episode's start (MetaWorld obs[4:7] is the handle's position).

The question (issue 13, drawer-open): does exploration ever open the drawer, i.e. does an opening enter the
replay buffer? drawer-open-v3 succeeds when the handle is within 3 cm of a target 20 cm out from rest, so an
episode whose handle moved 17 cm or more reached the success region (a success-level opening). The buffer is in
a TD3 checkpoint while its chunk runs (``rl/<method>/checkpoint.safetensors``: ``buffer.*``, one row per agent);
a finished chunk's final checkpoint drops it. Episodes are the buffer's rows in blocks of 500 (one environment
per agent, no early termination).

    python docs/experiments/scripts/drawer_displacement.py \
        --checkpoint runs/table2/chunks/train/raw/drawer-open-v3/rl/raw/checkpoint.safetensors
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from fdrl.envs import EPISODE_STEPS
from fdrl.evaluation.tables import markdown_table
from fdrl.io import load_tensors

HANDLE = slice(4, 7)
THRESHOLDS_M = (0.005, 0.02, 0.10, 0.17)  # 17 cm: the success region (target 20 cm out, 3 cm tolerance)
PER_BLOCK_THRESHOLD_M = 0.02  # the per-block column counts partial pulls of this size


def largest_displacement(observations: torch.Tensor, next_observations: torch.Tensor) -> torch.Tensor:
    """[episodes] the largest distance of the handle from its position at the episode's first step."""
    episodes = observations.shape[0] // EPISODE_STEPS
    start = observations[: episodes * EPISODE_STEPS : EPISODE_STEPS, HANDLE]
    handle = next_observations[: episodes * EPISODE_STEPS, HANDLE].reshape(episodes, EPISODE_STEPS, 3)
    return (handle - start[:, None]).norm(dim=-1).amax(dim=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a running drawer-open chunk's checkpoint")
    parser.add_argument("--block", type=int, default=20_000, help="steps per row of the per-block column")
    args = parser.parse_args(argv)
    tensors = load_tensors(args.checkpoint)
    if "buffer.observations" not in tensors:
        sys.exit(f"{args.checkpoint} holds no replay buffer (a finished chunk's checkpoint drops it)")
    observations, next_observations = tensors["buffer.observations"], tensors["buffer.next_observations"]
    per_block = args.block // EPISODE_STEPS
    header = ["agent", "episodes", *(f">= {t * 100:g} cm" for t in THRESHOLDS_M), "largest (cm)",
              f">= {PER_BLOCK_THRESHOLD_M * 100:g} cm per {args.block // 1000}k steps"]
    table = []
    for agent in range(observations.shape[0]):
        moved = largest_displacement(observations[agent], next_observations[agent])
        blocks = [int((b >= PER_BLOCK_THRESHOLD_M).sum()) for b in moved.split(per_block)]
        table.append([str(agent), str(len(moved)), *(str(int((moved >= t).sum())) for t in THRESHOLDS_M),
                      f"{moved.max() * 100:.1f}", " ".join(map(str, blocks))])
    print(f"{args.checkpoint}: {observations.shape[1]} steps per agent")
    print(markdown_table((header, table)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
