"""TD3's optimiser: ``torch.optim.Adam`` (Kingma & Ba 2015), with checkpoint keys that hold every state from the start.

``make_adam`` builds it fused (one kernel per step, eager or compiled), and also ``capturable`` where the update
runs in a CUDA graph (``rl.update_graph`` on a GPU: the step counters and learning-rate arithmetic stay on the
device). Every tensor's state exists from construction (zeros, step 0: what Adam's first step creates), so a
checkpoint written before the first update holds every key. The checkpoint keys are ``torch.optim.Adam``'s
per-parameter state flattened: ``<i>.exp_avg``, ``<i>.exp_avg_sq``, ``<i>.step`` (the keys of earlier fdrl
checkpoints too).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

KEYS = ("exp_avg", "exp_avg_sq", "step")


def make_adam(params: Iterable[torch.Tensor], lr: float, graphed: bool = False) -> torch.optim.Adam:
    """Adam at ``lr`` (betas 0.9, 0.999, eps 1e-8, no weight decay), fused; capturable too when ``graphed`` and the
    parameters are on a GPU."""
    params = list(params)
    capturable = graphed and params[0].device.type == "cuda"
    optimizer = torch.optim.Adam(params, lr=lr, fused=True, capturable=capturable)
    load_adam_state(optimizer, {f"{i}.{k}": torch.zeros_like(p) if k != "step" else torch.zeros(())
                                for i, p in enumerate(params) for k in KEYS})
    return optimizer


def adam_state(optimizer: torch.optim.Adam) -> dict[str, torch.Tensor]:
    """The moments and step counters by checkpoint key (``<i>.exp_avg``, ...)."""
    state = optimizer.state_dict()["state"]
    return {f"{i}.{k}": state[i][k] for i in state for k in KEYS}


@torch.no_grad()
def load_adam_state(optimizer: torch.optim.Adam, state: dict[str, torch.Tensor]) -> None:
    """Restore ``adam_state``'s tensors (copies, on each parameter's device); a parameter without saved moments
    keeps its current ones."""
    current = optimizer.state_dict()
    per_param = dict(current["state"])
    for i in range(len(current["param_groups"][0]["params"])):
        if f"{i}.step" in state:
            per_param[i] = {"exp_avg": state[f"{i}.exp_avg"].clone(), "exp_avg_sq": state[f"{i}.exp_avg_sq"].clone(),
                            "step": state[f"{i}.step"].reshape(()).clone().float()}
    optimizer.load_state_dict({"state": per_param, "param_groups": current["param_groups"]})
