"""Client summaries for similarity-weighted aggregation (section 3.4.2, 4.1): Gram fingerprints of z(s, a)."""

from __future__ import annotations

import numpy as np


def gram_fingerprint(embeddings: np.ndarray) -> np.ndarray:
    """Upper triangle (diagonal included, row-major) of Z^T Z / n for a batch Z of shape [n, D].

    Second-order statistics are invariant to a sign flip of every embedding. A stack [..., n, D] gives
    [..., D (D + 1) / 2]. Computed in float64.
    """
    z = np.asarray(embeddings, dtype=np.float64)
    n, d = z.shape[-2:]
    gram = np.matmul(np.swapaxes(z, -1, -2), z) / n
    rows, cols = np.triu_indices(d)
    return gram[..., rows, cols]


def client_summary(batches: np.ndarray) -> np.ndarray:
    """e_i: the mean Gram fingerprint over validation batches [K, n, D] (paper: K = 50 batches of n = 64)."""
    return gram_fingerprint(batches).mean(axis=0)
