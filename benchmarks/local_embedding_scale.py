"""The scale of the embeddings TD3 reads: Local's, trained during RL, against the pretrained methods' frozen ones.

Local's E_theta and F_phi live in its TD3 checkpoint (``rl/local/checkpoint.safetensors`` of a run or study
chunk: ``representation.*``, one row per agent); the pretrained methods' are the committed encoder files. On the
task's validation split it prints, per agent: ||s||, ||z(s)||, the mean per-dimension std of z(s), ||z(s, a)||,
and for Local the successes its evaluations recorded so far (from the checkpoint's results). The question: does
Local, the only method whose drawer-open agents opened the drawer repeatedly, hand TD3 inputs on the state's
scale where the frozen encoders hand it a large offset (docs/experiments/embedding-scale-2026-12-21.md)?

    CHUNK=runs/table2/chunks/train/local/drawer-open-v3
    python benchmarks/local_embedding_scale.py --checkpoint $CHUNK/rl/local/checkpoint.safetensors \
        --data runs/table2/data --pretrain results/table2/pretrain --task drawer-open-v3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from fdrl.config import RepresentationSection
from fdrl.data import load_client_data
from fdrl.evaluation.tables import markdown_table
from fdrl.io import load_tensors
from fdrl.rl.embeddings import StackedRepresentation, load_frozen
from fdrl.rl.train import checkpoint_state

HEADER = ["embeddings", "agent", "||s||", "||z(s)||", "z(s) std per dim", "||z(s, a)||", "evaluations won so far"]
PREFIX = "representation."


def local_representation(checkpoint: Path) -> tuple[StackedRepresentation, dict]:
    """Local's stacked E_theta and F_phi as its checkpoint holds them, and the checkpoint's bookkeeping."""
    state = checkpoint_state(checkpoint)
    tensors = {k.removeprefix(PREFIX): v for k, v in load_tensors(checkpoint).items() if k.startswith(PREFIX)}
    rep = StackedRepresentation([torch.Generator() for _ in state["agents"]], RepresentationSection())
    rep.load_state_dict(tensors)
    return rep, state


@torch.no_grad()
def rows(name: str, rep: StackedRepresentation, states: torch.Tensor, actions: torch.Tensor,
         won: list[str]) -> list[list[str]]:
    """One row per agent of ``rep`` on the same states (broadcast over the stack)."""
    k = rep.obs_mean.shape[0]
    z = rep.z(states.expand(k, -1, -1))
    z_sa = rep.z_sa(z, actions.expand(k, -1, -1))
    return [[name, str(i), f"{states.norm(dim=-1).mean():.2f}", f"{z[i].norm(dim=-1).mean():.2f}",
             f"{z[i].std(0).mean():.3f}", f"{z_sa[i].norm(dim=-1).mean():.2f}", won[i]] for i in range(k)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a local train run's rl checkpoint")
    parser.add_argument("--data", type=Path, required=True, help="a table2 run's data/ (fdrl collect)")
    parser.add_argument("--pretrain", type=Path, required=True, help="results/table2/pretrain or a run's")
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--methods", default="fdrl,fedavg,centralized")
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    split = load_client_data(args.data / args.task, args.task).validation
    states = torch.as_tensor(split.observations, dtype=torch.float32)[None]
    actions = torch.as_tensor(split.actions, dtype=torch.float32)[None]
    local, state = local_representation(args.checkpoint)
    won = [f"{sum(r[1] > 0 for r in results)} of {len(results)}" for results in state["results"]]
    table = rows(f"local (step {state['step']})", local, states, actions, won)
    for method in filter(None, args.methods.split(",")):
        paths = [args.pretrain / method / f"seed{k}" / "encoders" / f"{args.task}.safetensors"
                 for k in range(args.seeds)]
        table += rows(method, load_frozen(paths), states, actions, ["-"] * args.seeds)
    print(f"{args.task}, validation split ({states.shape[1]} rows)")
    print(markdown_table((HEADER, table)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
