"""Replay buffers of K agents stepping in lockstep, stored as stacked tensors ``[K, capacity, ...]``.

All agents add one transition per step, so they share the fill level and write position; each agent
samples its own indices from its own generator. The fields are columns of one table ``[K * capacity, 84]``
(``data[field]`` are views of it), so a minibatch of all agents is one ``index_select``. ``dones`` holds
terminations only: a time-limit truncation is not terminal in the TD target (the next state is real and stored).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from fdrl.data import Transitions

FIELDS = ("observations", "actions", "rewards", "next_observations", "dones")


class Batch(NamedTuple):
    """A minibatch of every agent: observations [K, B, 39], actions [K, B, 4], rewards and dones [K, B]."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_observations: torch.Tensor
    dones: torch.Tensor


class StackedReplayBuffer:
    """A ring buffer per agent; ``add`` writes row ``position`` of every agent at once."""

    def __init__(self, agents: int, capacity: int, obs_dim: int, action_dim: int, device: torch.device | str):
        self.agents, self.capacity, self.device = agents, capacity, torch.device(device)
        widths = {"observations": obs_dim, "actions": action_dim, "rewards": 1, "next_observations": obs_dim,
                  "dones": 1}
        self.table = torch.zeros((agents * capacity, sum(widths.values())), dtype=torch.float32, device=self.device)
        self.columns: dict[str, slice | int] = {}  # a scalar field is one column (int: no trailing dimension)
        start = 0
        for key in FIELDS:
            self.columns[key] = slice(start, start + widths[key]) if widths[key] > 1 else start
            start += widths[key]
        rows = self.table.view(agents, capacity, -1)
        self.data = {k: rows[..., self.columns[k]] for k in FIELDS}
        self.position = 0
        self.size = 0
        self._offsets = torch.arange(agents, device=self.device)[:, None] * capacity

    def add(self, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_observations: np.ndarray,
            dones: np.ndarray) -> None:
        """Store one transition per agent (arrays with leading dimension K)."""
        row = np.concatenate([np.asarray(v, dtype=np.float32).reshape(self.agents, -1)
                              for v in (observations, actions, rewards, next_observations, dones)], axis=1)
        self.table[self.position :: self.capacity] = torch.from_numpy(row).to(self.device)
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def write(self, k: int, table: Transitions, reward_scale: float = 1.0) -> None:
        """Agent k's rows ``[0, len(table))`` from an offline table (its terminations as dones, its rewards times
        ``reward_scale``, as ``add`` stores the environment's); the fill level and position are the caller's."""
        n = len(table)
        for field, values in (("observations", table.observations), ("actions", table.actions),
                              ("rewards", np.asarray(table.rewards, np.float32) * np.float32(reward_scale)),
                              ("next_observations", table.next_observations), ("dones", table.terminations)):
            self.data[field][k, :n] = torch.as_tensor(np.asarray(values, np.float32), device=self.device)

    def prefill(self, tables: Sequence[Transitions], reward_scales: Sequence[float]) -> None:
        """Every agent's first rows from its offline table (``rl.replay_offline``); then ``add`` goes on after
        them. All tables have the same length (agents share the write position), at most the capacity."""
        lengths = {len(t) for t in tables}
        if len(tables) != self.agents or len(lengths) != 1 or max(lengths) > self.capacity:
            raise ValueError(f"prefill needs {self.agents} tables of one length <= {self.capacity}, got {lengths}")
        for k, (table, scale) in enumerate(zip(tables, reward_scales, strict=True)):
            self.write(k, table, scale)
        self.size = lengths.pop()
        self.position = self.size % self.capacity

    def sample(self, indices: np.ndarray | torch.Tensor) -> Batch:
        """The rows ``indices [K, B]`` (agent k's row indices in ``indices[k]``; a host array or a device tensor)."""
        idx = indices if isinstance(indices, torch.Tensor) else torch.as_tensor(indices, device=self.device)
        rows = self.table.index_select(0, (idx + self._offsets).reshape(-1)).view(*idx.shape, -1)
        return Batch(*(rows[..., self.columns[k]] for k in FIELDS))

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The filled rows, in storage order, and the write position (for checkpoints)."""
        state = {f"buffer.{k}": v[:, : self.size] for k, v in self.data.items()}
        state["buffer.position"] = torch.tensor([self.position, self.size], dtype=torch.int64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.position, self.size = (int(v) for v in state["buffer.position"])
        for k in FIELDS:
            self.data[k][:, : self.size] = state[f"buffer.{k}"].to(self.device)
