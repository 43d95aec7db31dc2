"""E_theta and F_phi (section 3.4.1, 4.1) and their file format.

``StateEncoder``: raw observation s (39) -> z(s) (16), an MLP 39 -> 64 -> 64 -> 16 with ReLU, applied
after a fixed standardisation ``(s - obs_mean) / obs_std`` (identity unless
``representation.observation_std_floor`` > 0). ``DynamicsModule``: [z(s), a] -> z_hat(s, a) (16), an MLP
20 -> 64 -> 64 -> 16; z_hat is both the predicted next latent (eq 6) and the state-action embedding
z(s, a) used downstream. ``dynamics_form = residual`` adds z(s) to the MLP's output.

File contract (``layout.encoder(method, task)``): one safetensors file with the state_dicts of both
modules under the prefixes ``encoder.`` and ``dynamics.`` (keys like ``encoder.net.0.weight``,
``encoder.obs_mean``, ``dynamics.net.4.bias``) and metadata ``{"dynamics_form": "paper" | "residual"}``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from fdrl.config import RepresentationSection
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import DataError
from fdrl.io import load_metadata, load_tensors, save_tensors

DYNAMICS_FORMS = ("paper", "residual")


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear/ReLU layers ``in_dim -> hidden... -> out_dim`` (no activation on the output)."""
    sizes = [in_dim, *hidden, out_dim]
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class StateEncoder(nn.Module):
    """E_theta: s -> z(s) (section 4.1), with a fixed input standardisation held in buffers."""

    def __init__(self, obs_dim: int = OBS_DIM, hidden: Sequence[int] = (64, 64), latent_dim: int = 16):
        super().__init__()
        self.net = mlp(obs_dim, hidden, latent_dim)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net((obs - self.obs_mean) / self.obs_std)


class DynamicsModule(nn.Module):
    """F_phi: (z(s), a) -> z_hat(s, a) = z(s, a) (section 3.4.1); ``residual`` adds z(s) to the output."""

    def __init__(self, latent_dim: int = 16, action_dim: int = ACTION_DIM, hidden: Sequence[int] = (64, 64),
                 residual: bool = False):
        super().__init__()
        self.net = mlp(latent_dim + action_dim, hidden, latent_dim)
        self.residual = residual

    @property
    def form(self) -> str:
        return "residual" if self.residual else "paper"

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        out = self.net(torch.cat([z, action], dim=-1))
        return z + out if self.residual else out


def build_networks(cfg: RepresentationSection) -> tuple[StateEncoder, DynamicsModule]:
    """Freshly initialised E_theta and F_phi for ``cfg`` (PyTorch's default Linear init, global RNG)."""
    encoder = StateEncoder(OBS_DIM, cfg.encoder_hidden, cfg.latent_dim)
    dynamics = DynamicsModule(cfg.latent_dim, ACTION_DIM, cfg.dynamics_hidden, cfg.dynamics_form == "residual")
    return encoder, dynamics


def save_representation(path: Path | str, encoder: StateEncoder, dynamics: DynamicsModule) -> None:
    """Write both modules to one safetensors file (the encoder file contract above), atomically."""
    tensors = {f"encoder.{k}": v for k, v in encoder.state_dict().items()}
    tensors |= {f"dynamics.{k}": v for k, v in dynamics.state_dict().items()}
    save_tensors(path, tensors, metadata={"dynamics_form": dynamics.form})


def _layer_sizes(tensors: dict[str, torch.Tensor], prefix: str, path: Path) -> list[int]:
    """[in, hidden..., out] of the MLP stored under ``prefix.net.<k>.weight``."""
    pattern = re.compile(rf"^{re.escape(prefix)}\.net\.(\d+)\.weight$")
    weights = sorted((int(m.group(1)), tensors[k]) for k in tensors if (m := pattern.match(k)))
    if not weights:
        raise DataError(f"{path} holds no {prefix}.net.*.weight tensors; it is not an fdrl encoder file, "
                        f"rerun `fdrl pretrain`")
    return [weights[0][1].shape[1]] + [w.shape[0] for _, w in weights]


def load_representation(path: Path | str, device: str | torch.device = "cpu") -> tuple[StateEncoder, DynamicsModule]:
    """Read a file written by ``save_representation``: (E_theta, F_phi) in eval mode on ``device``."""
    path = Path(path)
    tensors = load_tensors(path, "cpu")
    bad = sorted(k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:
        raise DataError(f"{path} holds NaN or inf values (in {bad[0]}); delete it and rerun `fdrl pretrain`")
    form = load_metadata(path).get("dynamics_form", "paper")
    if form not in DYNAMICS_FORMS:
        raise DataError(f"{path} has dynamics_form {form!r}, expected one of {', '.join(DYNAMICS_FORMS)}; "
                        f"rerun `fdrl pretrain`")
    enc_sizes = _layer_sizes(tensors, "encoder", path)
    dyn_sizes = _layer_sizes(tensors, "dynamics", path)
    latent_dim = enc_sizes[-1]
    encoder = StateEncoder(enc_sizes[0], enc_sizes[1:-1], latent_dim)
    dynamics = DynamicsModule(latent_dim, dyn_sizes[0] - latent_dim, dyn_sizes[1:-1], form == "residual")
    for prefix, module in (("encoder", encoder), ("dynamics", dynamics)):
        state = {k.removeprefix(prefix + "."): v for k, v in tensors.items() if k.startswith(prefix + ".")}
        try:
            module.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0]
            raise DataError(f"{path} does not match the {prefix} architecture ({first}); rerun `fdrl pretrain`") \
                from None
    return encoder.to(device).eval(), dynamics.to(device).eval()
