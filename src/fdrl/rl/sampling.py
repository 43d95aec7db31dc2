"""Counter-based random draws on the device: each agent's minibatch indices and target smoothing noise as a pure
function of (the agent's key, the update's number, the element), for ``rl.device_sampling``.

A draw is ``hash(key_k, counter, stream, j)`` with a 32-bit integer mixer evaluated in int64 tensor arithmetic
(every product stays below 2^63, so it is exact and the same on every device, eager or compiled, CPU or CUDA).
No generator state exists: agent k's draws at update t depend on nothing but its own key and t, so agent k in a
batch draws exactly what it draws alone, a resumed run draws what the uninterrupted one drew (t is
``BatchedTD3.updates``, in the checkpoint), and the draws can sit inside a captured CUDA graph (the counter is a
device tensor). The minibatch indices are uniform on ``[0, size)`` up to a bias below size / 2^53; the noise is
N(0, 1) by Box-Muller on two 24-bit uniforms. The streams differ from the host path's numpy generators, so
``rl.device_sampling`` changes results (the same distribution, other numbers).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

M32 = 0xFFFFFFFF
MIX = 0x45D9F3B
"""The multiplier of ``mix32`` (below 2^31: a product with a 32-bit value fits in int64)."""
INDEX_STREAM, NOISE_STREAM = 1, 2


def mix32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash (xor-shift-multiply, twice) of int64 tensors holding values in [0, 2^32)."""
    x = ((x ^ (x >> 16)) * MIX) & M32
    x = ((x ^ (x >> 16)) * MIX) & M32
    return x ^ (x >> 16)


def agent_keys(seeds: Sequence[int], device: torch.device | str) -> torch.Tensor:
    """Each agent's 32-bit key ``[K]`` (int64), derived from its seed alone."""
    keys = [int(np.random.SeedSequence([int(s), 3]).generate_state(1)[0]) for s in seeds]
    return torch.tensor(keys, dtype=torch.int64, device=device)


def words(keys: torch.Tensor, counter: torch.Tensor, stream: int, n: int) -> torch.Tensor:
    """``n`` 32-bit words per agent ``[K, n]`` (int64) for update ``counter`` (a 0-d int64 tensor) and ``stream``."""
    base = mix32(keys ^ (stream * 0x9E3779B1 & M32))
    base = mix32(base ^ (counter & M32))
    base = mix32(base ^ ((counter >> 32) & M32))
    j = torch.arange(n, dtype=torch.int64, device=keys.device)
    return mix32(mix32(base[:, None] ^ j) ^ base[:, None])


def indices_with_replacement(keys: torch.Tensor, counter: torch.Tensor, size: torch.Tensor, batch: int) -> torch.Tensor:
    """Each agent's ``batch`` row indices ``[K, batch]``, drawn uniformly on ``[0, size)`` with replacement
    (``size``: a 0-d int64 tensor)."""
    w = words(keys, counter, INDEX_STREAM, 2 * batch)
    value = (w[:, :batch] << 21) | (w[:, batch:] >> 11)  # 53 random bits
    return value % size


def standard_normal(keys: torch.Tensor, counter: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """N(0, 1) draws ``[K, *shape]`` (float32) by Box-Muller: sqrt(-2 ln u1) cos(2 pi u2), u1 in (0, 1]."""
    n = int(np.prod(shape))
    w = words(keys, counter, NOISE_STREAM, 2 * n)
    u1 = ((w[:, :n] >> 8) + 1).to(torch.float32) * 2.0**-24
    u2 = (w[:, n:] >> 8).to(torch.float32) * 2.0**-24
    z = torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * torch.pi) * u2)
    return z.view(keys.shape[0], *shape)


def draws(keys: torch.Tensor, counter: torch.Tensor, size: torch.Tensor, batch: int, action_dim: int, std: float
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """One update's minibatch indices ``[K, batch]`` and target smoothing noise ``[K, batch, action_dim]`` with
    standard deviation ``std`` (unclipped), as the host path's ``BatchedTrainer.sample_minibatch`` draws them."""
    return (indices_with_replacement(keys, counter, size, batch),
            standard_normal(keys, counter, (batch, action_dim)) * std)
