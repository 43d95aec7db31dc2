"""Downstream control (section 3.5, Algorithm 2): batched TD3 with frozen embeddings, local and raw baselines."""
