"""The representation object: K stacked pairs (E_theta, F_phi), eq 1-8 assembled once, and their file format.

``StackedRepresentation`` holds K members (clients or agents; member k = slice ``[k]`` of every tensor):
E_theta, raw observation s (39) -> z(s) (16), an MLP 39 -> 64 -> 64 -> 16 with ReLU (section 4.1), applied
after a fixed standardisation ``(s - obs_mean) / obs_std`` (identity unless
``representation.observation_std_floor`` > 0); F_phi, [z(s), a] -> z_hat(s, a) (16), an MLP 20 -> 64 -> 64 -> 16.
z_hat is both the predicted next latent (eq 6) and the state-action embedding z(s, a) read downstream;
``dynamics_form = residual`` adds z(s) to the MLP's output. ``output_norm`` (ours, TD7's AvgL1Norm or LayerNorm)
normalises both outputs. With ``dynamics_target = ema`` it also holds the target encoder that gives eq 6-8's z(s').

``losses(batch, cfg)`` is the one place that assembles eq 1-8: encode the four state batches in one forward,
eq 1-5 on z, F_phi on z(s) (detached: the stop-gradient of section 3.4.1, unless
``dynamics_shapes_encoder``), eq 6-8 against z(s') (detached). Pretraining (``ClientStack``, whose step passes
its parameters explicitly for ``torch.func``), the final F_phi fit, the ``local`` baseline and TD3's inputs
(``z``, ``z_sa``) all use this object; ``tests/representation_reference.py`` is the readable per-client reference.

File contract (``layout.encoder(method, task, seed)``): one safetensors file per member with its tensors under
``encoder.`` and ``dynamics.`` (``encoder.net.0.weight`` [out, in], ..., ``encoder.obs_mean``,
``encoder.obs_std``, ``dynamics.net.4.bias``) and metadata ``{"dynamics_form": "paper" | "residual"}``, or,
with an ``output_norm`` other than ``none``, one key ``architecture`` holding both as sorted JSON (safetensors
writes metadata keys in no fixed order, so one key keeps files byte-reproducible; ``none`` keeps the earlier
files' bytes). ``save_representation`` writes one member; ``load_representation`` stacks files straight into a
frozen ``StackedRepresentation``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from fdrl.config import RepresentationSection
from fdrl.envs import ACTION_DIM, OBS_DIM
from fdrl.errors import ConfigError, DataError
from fdrl.io import load_metadata, load_tensors, save_tensors
from fdrl.nn.stacked import StackedMLP
from fdrl.representation.dynamics import STATE_ACTION_TERMS, state_action_losses
from fdrl.representation.priors import STATE_TERMS, state_losses

LOSS_TERMS = (*STATE_TERMS, "state_total", *STATE_ACTION_TERMS, "state_action_total")
"""Keys of the dict ``StackedRepresentation.losses`` returns (and of every per-epoch loss record), in this order."""
DYNAMICS_FORMS = ("paper", "residual")
OUTPUT_NORMS = ("none", "avg_l1", "layer_norm")
AVG_L1_EPS = 1e-8
"""AvgL1Norm's lower bound on mean |x| (TD7.py: ``x / x.abs().mean(-1, keepdim=True).clamp(min=1e-8)``)."""
LAYER_NORM_EPS = 1e-5
"""LayerNorm's epsilon (PyTorch's default)."""


def normalise_output(x: torch.Tensor, kind: str) -> torch.Tensor:
    """``representation.output_norm`` over the last dim: none; avg_l1 = x / max(mean |x|, 1e-8) (TD7's AvgL1Norm);
    layer_norm = (x - mean) / sqrt(var + 1e-5), biased var, no affine parameters."""
    if kind == "avg_l1":
        return x / x.abs().mean(-1, keepdim=True).clamp(min=AVG_L1_EPS)
    if kind == "layer_norm":
        return F.layer_norm(x, x.shape[-1:], eps=LAYER_NORM_EPS)
    return x


class LossBatch(NamedTuple):
    """One step's rows of every member, raw (unstandardised): ``states`` [K, 4B, 39] = (s_t1, s'_t1, s_t2, s'_t2);
    ``actions`` [K, (2 + W) B, 4] = (a_t1, a_t2, then W blocks of wrong actions a~ of t1: W = 1 for eq 7,
    ``wrong_action_count`` for InfoNCE); ``rewards`` [K, 2B] = (r_t1, r_t2)."""

    states: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor


def _default_linears(sizes: Sequence[int]) -> list[nn.Linear]:
    """``nn.Linear`` layers ``sizes[0] -> ... -> sizes[-1]`` with PyTorch's default init from the global RNG."""
    return [nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]


class StackedRepresentation(nn.Module):
    """K pairs (E_theta, F_phi). ``z(obs [K,B,39]) -> [K,B,D]``; ``z_sa(z, a) -> [K,B,D]``; ``losses(batch, cfg)``.

    ``StackedRepresentation(generators, cfg)``: member k drawn from ``generators[k]`` (the ``local`` baseline);
    ``from_seeds(seeds, cfg)``: member k initialised as ``nn.Linear``s under ``torch.manual_seed(seeds[k])``
    (pretraining's theta^0). Methods that take ``layers`` compute with those tensors in place of the parameters
    (the functional form of the pretraining step).
    """

    def __init__(self, generators: Sequence[torch.Generator], cfg: RepresentationSection) -> None:
        super().__init__()
        K, D = len(generators), cfg.latent_dim
        if cfg.dynamics_form not in DYNAMICS_FORMS or cfg.output_norm not in OUTPUT_NORMS:
            raise ConfigError(f"representation.dynamics_form {cfg.dynamics_form!r} / output_norm {cfg.output_norm!r}: "
                              f"choose from {DYNAMICS_FORMS} / {OUTPUT_NORMS}")
        self.cfg = cfg
        self.encoder = StackedMLP.seeded(generators, [OBS_DIM, *cfg.encoder_hidden, D])
        self.dynamics = StackedMLP.seeded(generators, [D + ACTION_DIM, *cfg.dynamics_hidden, D])
        self.register_buffer("obs_mean", torch.zeros(K, 1, OBS_DIM))
        self.register_buffer("obs_std", torch.ones(K, 1, OBS_DIM))
        self.residual = cfg.dynamics_form == "residual"
        self.output_norm = cfg.output_norm
        self.latent_dim = D
        self.target_encoder: StackedMLP | None = None
        if cfg.dynamics_target == "ema":
            self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)

    @classmethod
    def from_seeds(cls, seeds: Sequence[int], cfg: RepresentationSection) -> StackedRepresentation:
        """Member k initialised exactly as a lone client with ``seeds[k]``: E_theta's then F_phi's ``nn.Linear``
        layers built under ``torch.manual_seed(seeds[k])`` (the global RNG is restored afterwards)."""
        rep = cls([torch.Generator() for _ in seeds], cfg)
        D = cfg.latent_dim
        with torch.no_grad():
            for k, seed in enumerate(seeds):
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(seed)
                    layers = (_default_linears([OBS_DIM, *cfg.encoder_hidden, D])
                              + _default_linears([D + ACTION_DIM, *cfg.dynamics_hidden, D]))
                params = [t for lin in layers for t in (lin.weight, lin.bias)]
                for target, value in zip([*rep.encoder.parameters(), *rep.dynamics.parameters()], params, strict=True):
                    target[k].copy_(value)
        rep.reset_target()
        return rep

    def __len__(self) -> int:
        return self.obs_mean.shape[0]

    # ------------------------------------------------------------------ embeddings

    def z(self, obs: torch.Tensor, layers: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """State embedding z(s): E_theta on the standardised observation, then ``output_norm``."""
        return normalise_output(self.encoder((obs - self.obs_mean) / self.obs_std, layers), self.output_norm)

    def z_sa(self, z: torch.Tensor, action: torch.Tensor, layers: Sequence[torch.Tensor] | None = None
             ) -> torch.Tensor:
        """State-action embedding z(s, a) = F_phi([z(s), a]) (plus z(s) in the residual form), then ``output_norm``."""
        out = self.dynamics(torch.cat([z, action], dim=-1), layers)
        return normalise_output(z + out if self.residual else out, self.output_norm)

    def target_z(self, obs: torch.Tensor, target: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """z(s) of the EMA target encoder (``dynamics_target = ema``), detached; ``target`` overrides its tensors."""
        if target is None:
            if self.target_encoder is None:
                raise ConfigError("representation.dynamics_target = ema needs a target encoder, but this "
                                  "representation was built without one; build it with that setting")
            target = list(self.target_encoder.parameters())
        return self.z(obs, target).detach()

    # ------------------------------------------------------------------ eq 1-8

    def state_action_losses(self, z: torch.Tensor, z_next: torch.Tensor, action: torch.Tensor,
                            wrong_actions: torch.Tensor, cfg: RepresentationSection,
                            layers: Sequence[torch.Tensor] | None = None, fused: bool = True
                            ) -> dict[str, torch.Tensor]:
        """Eq 6-8 (``dynamics.state_action_losses``) of F_phi from z(s) = ``z`` to the target ``z_next``, both as
        given (the caller detaches); ``wrong_actions`` [K, W B, 4]: W blocks of wrong actions.

        ``fused``: one F_phi forward over the true and wrong rows (pretraining's step); False: one forward per block
        (the ``local`` baseline and the final fit, whose float rounding, and so results, are those of that form).
        """
        batch = action.shape[1]
        count = wrong_actions.shape[1] // batch
        if fused:
            predictions = self.z_sa(torch.cat([z] * (1 + count), dim=1), torch.cat([action, wrong_actions], dim=1),
                                    layers).split(batch, dim=1)
        else:
            predictions = [self.z_sa(z, a, layers) for a in (action, *wrong_actions.split(batch, dim=1))]
        z_pred, wrong = predictions[0], list(predictions[1:])
        return state_action_losses(z, z_pred, wrong if count > 1 else wrong[0], z_next, cfg)

    def losses(self, batch: LossBatch, cfg: RepresentationSection, layers: Sequence[torch.Tensor] | None = None,
               target: Sequence[torch.Tensor] | None = None, fused: bool = True) -> dict[str, torch.Tensor]:
        """Every loss term of eq 1-8 (``LOSS_TERMS``), one value per member [K], for one step's ``batch``.

        ``layers``: E_theta's then F_phi's tensors in place of the parameters; ``target``: the EMA target
        encoder's (``dynamics_target = ema``). z(s) enters F_phi detached unless ``dynamics_shapes_encoder``;
        eq 6-8's target z(s') is always detached: the current E_theta's (``online``) or the target encoder's.
        ``fused``: see ``state_action_losses``.
        """
        enc_layers = dyn_layers = None
        if layers is not None:
            count = len(list(self.encoder.parameters()))
            enc_layers, dyn_layers = layers[:count], layers[count:]
        size = batch.rewards.shape[1] // 2
        z1, z1_next, z2, z2_next = self.z(batch.states, enc_layers).split(size, dim=1)
        a1, a2, wrong = batch.actions[:, :size], batch.actions[:, size:2 * size], batch.actions[:, 2 * size:]
        r1, r2 = batch.rewards.split(size, dim=1)
        terms = state_losses(z1, z1_next, z2, z2_next, a1, a2, r1, r2, cfg)
        z_s = z1 if cfg.dynamics_shapes_encoder else z1.detach()  # stop-gradient of section 3.4.1
        if cfg.dynamics_target == "ema":
            z_target = self.target_z(batch.states[:, size:2 * size], target)
        else:
            z_target = z1_next.detach()
        return terms | self.state_action_losses(z_s, z_target, a1, wrong, cfg, dyn_layers, fused)

    # ------------------------------------------------------------------ state

    def reset_target(self) -> None:
        """Set the EMA target encoder (if any) to a copy of E_theta (its value at initialisation and loading)."""
        if self.target_encoder is not None:
            with torch.no_grad():
                for t, p in zip(self.target_encoder.parameters(), self.encoder.parameters(), strict=True):
                    t.copy_(p)

    @torch.no_grad()
    def update_target(self, tau: float) -> None:
        """target <- target + tau (E_theta - target) for every member (``torch.lerp``); nothing without a target."""
        if self.target_encoder is not None:
            for t, p in zip(self.target_encoder.parameters(), self.encoder.parameters(), strict=True):
                t.lerp_(p.detach(), tau)

    def freeze(self) -> StackedRepresentation:
        """Make every parameter constant (Algorithm 2: encoder parameters never change)."""
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    def member_tensors(self, k: int) -> dict[str, torch.Tensor]:
        """Member k's tensors under the file contract's names, in the file's order (copies on the CPU)."""
        out = {f"encoder.{n}": p[k].detach().cpu().clone() for n, p in self.encoder.named_parameters()}
        out |= {"encoder.obs_mean": self.obs_mean[k, 0].detach().cpu().clone(),
                "encoder.obs_std": self.obs_std[k, 0].detach().cpu().clone()}
        return out | {f"dynamics.{n}": p[k].detach().cpu().clone() for n, p in self.dynamics.named_parameters()}

    def select(self, members: Sequence[int]) -> StackedRepresentation:
        """A new representation holding copies of ``members`` (target encoder included), on the same device."""
        rep = type(self)([torch.Generator() for _ in members], self.cfg).to(self.obs_mean.device)
        index = torch.as_tensor(list(members), device=self.obs_mean.device)
        with torch.no_grad():
            for mine, theirs in zip(rep.state_dict().values(), self.state_dict().values(), strict=True):
                mine.copy_(theirs[index])
        return rep


# ----------------------------------------------------------------------------- the file format


def save_representation(path: Path | str, rep: StackedRepresentation, member: int = 0) -> None:
    """Write member ``member`` of ``rep`` as one encoder file (the contract above), atomically."""
    form = "residual" if rep.residual else "paper"
    metadata = {"dynamics_form": form}
    if rep.output_norm != "none":  # one key: safetensors writes a header's metadata keys in no fixed order
        metadata = {"architecture": json.dumps({"dynamics_form": form, "output_norm": rep.output_norm},
                                               sort_keys=True)}
    save_tensors(path, rep.member_tensors(member), metadata=metadata)


def _layer_sizes(tensors: dict[str, torch.Tensor], prefix: str, path: Path) -> list[int]:
    """[in, hidden..., out] of the MLP stored under ``prefix.net.<k>.weight``."""
    pattern = re.compile(rf"^{re.escape(prefix)}\.net\.(\d+)\.weight$")
    weights = sorted((int(m.group(1)), tensors[k]) for k in tensors if (m := pattern.match(k)))
    if not weights:
        raise DataError(f"{path} holds no {prefix}.net.*.weight tensors; it is not an fdrl encoder file, "
                        f"rerun `fdrl pretrain`")
    return [weights[0][1].shape[1]] + [w.shape[0] for _, w in weights]


def _read_file(path: Path) -> tuple[dict[str, torch.Tensor], RepresentationSection]:
    """One encoder file's tensors and the architecture they imply (as a ``RepresentationSection``)."""
    tensors = load_tensors(path, "cpu")
    bad = sorted(k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:
        raise DataError(f"{path} holds NaN or inf values (in {bad[0]}); delete it and rerun `fdrl pretrain`")
    metadata = load_metadata(path)
    if "architecture" in metadata:
        try:
            metadata = json.loads(metadata["architecture"])
        except ValueError:
            raise DataError(f"{path} has an unreadable architecture entry; rerun `fdrl pretrain`") from None
    form, norm = metadata.get("dynamics_form", "paper"), metadata.get("output_norm", "none")
    if form not in DYNAMICS_FORMS or norm not in OUTPUT_NORMS:
        raise DataError(f"{path} has dynamics_form {form!r} / output_norm {norm!r}, expected one of "
                        f"{', '.join(DYNAMICS_FORMS)} / {', '.join(OUTPUT_NORMS)}; rerun `fdrl pretrain`")
    enc, dyn = _layer_sizes(tensors, "encoder", path), _layer_sizes(tensors, "dynamics", path)
    if enc[0] != OBS_DIM or dyn[0] != enc[-1] + ACTION_DIM or dyn[-1] != enc[-1]:
        raise DataError(f"{path} does not match the encoder architecture (E_theta {enc}, F_phi {dyn}; expected "
                        f"{OBS_DIM} inputs and F_phi [z, a] -> z); rerun `fdrl pretrain`")
    arch = dataclasses.replace(RepresentationSection(), latent_dim=enc[-1], encoder_hidden=enc[1:-1],
                               dynamics_hidden=dyn[1:-1], dynamics_form=form, output_norm=norm)
    return tensors, arch


def load_representation(paths: Sequence[Path | str], device: torch.device | str = "cpu") -> StackedRepresentation:
    """Stack the encoder files ``paths`` (member k = ``paths[k]``) into a frozen representation on ``device``.

    The architecture is read from the files; files of one stack must share it (layer sizes, form, norm).
    """
    paths = [Path(p) for p in paths]
    files = [_read_file(p) for p in paths]
    arch = files[0][1]
    rep = StackedRepresentation([torch.Generator() for _ in paths], arch)
    expected = {n: tuple(t.shape) for n, t in rep.member_tensors(0).items()}
    with torch.no_grad():
        for k, ((tensors, other), path) in enumerate(zip(files, paths, strict=True)):
            shapes = {n: tuple(t.shape) for n, t in tensors.items()}
            if other != arch or shapes != expected:
                raise DataError(f"{path}: its architecture differs from {paths[0]}'s (layer sizes, dynamics_form or "
                                f"output_norm); the encoders of one method must share one: rerun `fdrl pretrain`")
            for name, p in [*(("encoder." + n, p) for n, p in rep.encoder.named_parameters()),
                            *(("dynamics." + n, p) for n, p in rep.dynamics.named_parameters())]:
                p[k].copy_(tensors[name])
            rep.obs_mean[k, 0].copy_(tensors["encoder.obs_mean"])
            rep.obs_std[k, 0].copy_(tensors["encoder.obs_std"])
    return rep.freeze().to(device).eval()
