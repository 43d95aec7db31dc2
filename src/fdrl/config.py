"""Typed configuration of every stage, in one place: one pydantic model per section, one `param(...)` per key.

What a key's source, paper value and effect mean: ``KEYS_EXPLAINED``, the header of ``docs/hyperparameters.md``.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass as model
from pydantic_core import PydanticCustomError

from fdrl.envs import PAPER_TASKS, TASK_SETS, resolve_tasks
from fdrl.errors import ConfigError, did_you_mean

TASKS: tuple[str, ...] = PAPER_TASKS
"""The paper's seven MetaWorld v3 tasks (section 4.1), one federated client each (``run.tasks``' default)."""

PRETRAIN_METHODS: tuple[str, ...] = ("fdrl", "fedavg", "centralized")
"""Methods with a federated/pooled representation pretraining stage (section 4.2)."""

PAPER_METHODS: tuple[str, ...] = (*PRETRAIN_METHODS, "local", "raw")
"""The paper's five compared methods: three pretrained encoders, local end-to-end, raw states (section 4.2)."""

METHODS: tuple[str, ...] = (*PAPER_METHODS, "sale")
"""Every method: the paper's five and ``sale`` (TD3 + TD7's SALE, Fujimoto et al. 2023; no pretraining stage,
``fdrl.rl.sale``)."""

CONFIG_DIR = Path(__file__).resolve().parent / "presets"  # package data; `configs/` in the repository links here


class _NotInPaper:
    """Marker: the paper gives no value for this key."""

    def __repr__(self) -> str:
        return "not in the paper"


NOT_IN_PAPER: Any = _NotInPaper()
EFFECTS = ("result", "rounding", "execution", "report")
"""What changing a config key does to a run (``param``'s ``effect``)."""
SOURCES = ("paper", "inferred", "literature", "ours")
"""Where a config key's default comes from (``param``'s ``source``)."""
INT64_MAX = 2**63 - 1
"""Integer keys without a maximum stop here: numpy and torch hold them in 64 bits."""

KEYS_EXPLAINED = """\
Every config key, generated from the fields of `src/fdrl/config.py` by
`python -m fdrl.config > docs/hyperparameters.md`; a test keeps the two in sync. Override any key with
`--set section.key=value`; presets in `configs/` change some of them, and `--preset paper` (`configs/paper.toml`)
is the paper as written. Unknown keys, wrong types, choices and out-of-range values are refused by the model (also
on assignment) as a one-line `ConfigError` naming the key and the fix.

Source: where the default comes from. **paper** = a value the F-DRL paper states; **inferred** = a value the
paper implies without stating it; **literature** = from the cited work; **ours** = the paper leaves it open (the
reasoning, the work or the reason is in the meaning column or the details below each table).
Paper: the paper's value (or, for an algorithm it names, the algorithm as written) where it differs from our
default or is not its source (`=` = the default; empty = the paper leaves the key open). `fdrl run` prints the
deviations of its config from the paper (`deviations`) and the report lists them.

Effect: what changing the key does to a run, and so whether it may change between invocations of one
run directory (`fdrl run --out R --set KEY=VALUE` on an existing `R`). **result** = changes the results:
refused (`ConfigError` naming the key, old -> new; rerun with the same options or choose a new `--out`).
**rounding** = results equal only to float rounding (device, threads, compiled step): accepted with a
one-line warning. **execution** = bit-identical results (how the run is spread over processes and
machines, timeouts, checkpoint cadence) and **report** = only what the report shows: accepted silently;
the last three are never deviations of the method.
A few execution keys are bit-identical only under a condition (said in the column), else rounding:
the federation ones group clients into stacks and `representation.compile = auto` decides per stack
whether to compile; with `run.torch_threads = 0` method workers run one thread, the main process all.
An accepted change updates the run's `config.toml` (the report shows what ran last) and is recorded
in `stages/invocations.json`.
"""
"""The header of ``docs/hyperparameters.md``: what a key's source, paper value and effect mean."""


@dataclass(frozen=True)
class KeySpec:
    """One config key as its field declares it (``param``'s arguments, kept in the pydantic ``FieldInfo``).

    ``min``, ``max`` and ``choices`` bound each item of a list key; an int key without ``max`` stops at
    ``INT64_MAX`` (and without ``min`` at ``-INT64_MAX - 1``)."""

    key: str
    annotation: Any
    """``int``, ``float``, ``str``, ``bool``, ``list[str]`` or ``list[int]``."""
    default: Any
    min: float | None
    max: float | None
    choices: tuple[Any, ...] | None
    paper: Any
    source: str
    effect: str
    help: str
    details: str = ""


def param(
    default: Any,
    help: str,
    *,
    source: str = "ours",
    min: float | None = None,
    max: float | None = None,
    choices: tuple[Any, ...] | None = None,
    paper: Any = NOT_IN_PAPER,
    effect: str = "result",
    details: str = "",
) -> Any:
    """A config field (a pydantic ``Field``) carrying its documentation (a ``KeySpec``).

    ``source``, ``paper`` and ``effect`` mean what ``KEYS_EXPLAINED`` says; ``paper`` defaults to the default
    of a ``source="paper"`` key, and left out means the paper leaves the key open. ``help``: one line (<= 150
    characters); ``details``: the longer explanation, where one is needed, that only ``docs/hyperparameters.md``
    shows. Types are strict (no bool from 1, no int from "3"; a float takes an int); a list also takes ``a,b``
    (``--set``) and checks ``min``/``max``/``choices`` per item; a bool also takes the words true/false; a float
    with a range refuses NaN and inf; an int without a maximum stops at 64 bits (numpy and torch).
    """
    if effect not in EFFECTS:
        raise ValueError(f"effect {effect!r} is not one of {EFFECTS}")
    if source not in SOURCES:
        raise ValueError(f"source {source!r} is not one of {SOURCES}")
    if source == "paper" and paper is NOT_IN_PAPER:
        paper = default
    meta = KeySpec("", None, default, min, max, choices, paper, source, effect, help, details)
    if isinstance(default, list):
        info = Field(default_factory=lambda: list(default))
        info.metadata += [BeforeValidator(_as_list), AfterValidator(lambda v: [_check_item(meta, x) for x in v])]
    else:
        bounds: dict[str, Any] = {"ge": min, "le": max}
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            bounds["allow_inf_nan"] = min is None and max is None
        if isinstance(default, int) and not isinstance(default, bool):
            bounds.update(ge=-INT64_MAX - 1 if min is None else min, le=INT64_MAX if max is None else max)
        info = Field(default, strict=True, **bounds)
        if isinstance(default, bool):
            info.metadata.append(BeforeValidator(_bool_word))
        if isinstance(default, float):
            info.metadata.append(AfterValidator(lambda v: v + 0.0))  # -0.0 -> 0.0: one zero in config.toml
        if choices is not None:
            info.metadata.append(AfterValidator(lambda v: _check_item(meta, v)))
    info.metadata.append(meta)
    return info


def _as_list(value: Any) -> Any:
    """A list key given as ``a,b`` (``--set``) is a list; true/false is no list item (no 1 from true)."""
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value):
        raise PydanticCustomError("list_type", "a list item is true or false")
    return value


def _bool_word(value: Any) -> Any:
    return {"true": True, "false": False}.get(value.lower(), value) if isinstance(value, str) else value


def _check_item(meta: KeySpec, value: Any) -> Any:
    """A list item, or a scalar with choices: in ``choices`` and (list items) within ``min``/``max``."""
    if meta.choices is not None and value not in meta.choices:
        raise PydanticCustomError("not_a_choice", "not one of the choices", {"value": value})
    if meta.min is not None and value < meta.min:
        raise PydanticCustomError("below_min", "below the minimum", {"value": value})
    if (meta.max is not None and value > meta.max) or (isinstance(value, int) and abs(value) > INT64_MAX):
        raise PydanticCustomError("above_max", "above the maximum", {"value": value})
    return value


section = model(config=ConfigDict(extra="forbid", validate_assignment=True))
"""A config section: a pydantic dataclass that refuses unknown keys and validates every assignment."""


@section
class RunSection:
    """What to run: tasks, methods, seeds, device."""

    tasks: list[str] = param(list(TASKS), "MetaWorld v3 tasks, one federated client each: any of the 50 v3 task names "
                             "and the sets paper7, mt10, mt50", source="paper",
                             details="Section 4.1: N = 7, the paper7 set. mt10 and mt50 are MetaWorld's own MT10/MT50 "
                             "lists (fdrl.envs.task_set); set names expand in order when the config loads.")
    methods: list[str] = param(list(PAPER_METHODS), "methods compared downstream: ours and the four baselines of "
                               "section 4.2", source="paper")
    seed: int = param(0, "master seed: datasets, pretraining and the first RL seed derive from it", min=0)
    device: str = param("auto", "torch device for training: auto (cuda if available), cpu or cuda",
                        choices=("auto", "cpu", "cuda"), effect="rounding")
    episode_steps: int = param(500, "steps per episode in collection, RL and evaluation (section 4.1: \"capped at "
                               "500 environment steps\"; MetaWorld truncates at 500)", source="paper", min=1, max=500)
    torch_threads: int = param(
        1, "torch intra-op threads (0 = all cores); 1: our small batched matmuls gain little from more", min=0,
        effect="rounding", details="OpenMP threads waiting for a busy core slow every step on a shared machine; "
        "parallelism comes from federation.embedded_workers and batched agents instead "
        "(docs/experiments/settings.md).")
    executor: str = param(
        "local", "where the pretrain and train stages run: local = this machine, ray = Ray tasks on the cluster at "
        "run.address", choices=("local", "ray"), effect="execution", details="local runs rl.parallel_methods worker "
        "processes; ray runs one Ray task per method's pretraining and per method's training (fdrl.ray_executor; "
        "needs the ray extra); results are identical for either (docs/scaling.md).")
    address: str = param(
        "", "the Ray cluster of run.executor = ray: empty = a local Ray, auto = this machine's `ray start` cluster, "
        "or HOST:PORT", effect="execution",
        details="Empty starts a local Ray for this invocation (one CPU per usable core); HOST:PORT is the head "
        "node's GCS address (`ray start --head` prints it). Every node must see the run directory at the same path "
        "(a shared filesystem) unless run.storage is set.")
    storage: str = param(
        "", "where Ray tasks keep the run's files: empty = the run directory itself, else a pyarrow filesystem URI",
        effect="execution",
        details="Empty: every node mounts the run directory at the same path. A URI (s3://bucket/prefix, "
        "gs://bucket/prefix, hdfs://host/path, file:///abs/path): the driver uploads the run directory there, each "
        "task works in a node-local scratch copy and uploads every file as soon as it is written, and the driver "
        "downloads each finished stage's files back (fdrl.storage, docs/scaling.md). Unused by run.executor = local.")
    task_retries: int = param(
        3, "times a Ray task whose worker process or node died is started again; errors raised by the stage are not "
        "retried", min=0, effect="execution", details="A retried task resumes from the stage's last checkpoint "
        "(rl.checkpoint_every steps, every pretraining round).")


@section
class CollectSection:
    """Offline trajectories per client (section 3.4.1: a mixture of random and expert data)."""

    random_episodes: int = param(10, "uniform-random-action episodes per client (state-action coverage)", min=0)
    expert_episodes: int = param(10, "noisy scripted-expert episodes per client (metaworld.policies)", min=0)
    expert_action_noise: float = param(
        0.3, "std of Gaussian noise added to the expert's actions (clipped to [-1, 1]) for coverage", min=0.0,
        details="0.3 keeps the expert's success high while visiting off-path states.")
    validation_fraction: float = param(
        0.2, "fraction of each client's episodes (whole episodes) held out for validation and fingerprints",
        min=0.0, max=0.9)


@section
class RepresentationSection:
    """Local representation learning (section 3.4.1, 4.1): E_theta, F_phi and their losses (eq 1-8)."""

    latent_dim: int = param(16, "dimension D of z(s) and z(s,a)", source="paper", min=1)
    encoder_hidden: list[int] = param([64, 64], "hidden layers of the state encoder E_theta (ReLU)", source="paper",
                                      min=1)
    dynamics_hidden: list[int] = param([64, 64], "hidden layers of the action-conditioned module F_phi (section "
                                       "4.1 gives the sizes, not the activation: ReLU as E_theta's)", source="paper",
                                       min=1)
    dynamics_form: str = param("paper", "F_phi output: paper = MLP([z, a]) (section 4.1); residual = z + MLP([z, a]) "
                               "(use with weight_wrong_action 0.1)", source="paper",
                               choices=("paper", "residual"), details="How each compares with the trivial "
                               "z(s') ~ z(s): docs/experiments/validity-2026-12-15.md.")
    learning_rate: float = param(1e-4, "Adam learning rate of E_theta and F_phi", source="paper", min=0.0)
    batch_size: int = param(128, "minibatch size of local representation learning", source="paper", min=2)
    local_epochs: int = param(20, "passes over the client's training split per federated round", source="paper", min=1)
    temporal_alpha: float = param(2.0, "alpha in eq 1's action kernel exp(-alpha ||a||_1) (Botteghi et al. 2021)",
                                  source="literature", min=0.0)
    action_beta: float = param(10.0, "beta in eq 2-4's action kernel exp(-beta ||a1-a2||^2) (Botteghi et al. 2021)",
                               source="literature", min=0.0)
    weight_temporal: float = param(1.0, "w_temp in eq 5 (Botteghi et al. 2021)", source="literature", min=0.0)
    weight_causality: float = param(2.0, "w_caus in eq 5 (Botteghi et al. 2021)", source="literature", min=0.0)
    weight_proportionality: float = param(1.0, "w_prop in eq 5 (Botteghi et al. 2021)", source="literature", min=0.0)
    weight_repeatability: float = param(1.0, "w_rep in eq 5 (Botteghi et al. 2021)", source="literature", min=0.0)
    weight_variance: float = param(1.0, "w_var in eq 5; 1 = the weight of w_temp, w_prop and w_rep (VICReg's own "
                                   "weights, 25 for variance and invariance, belong to another loss)", min=0.0)
    variance_gamma: float = param(1.0, "VICReg target std gamma of each latent dimension (Bardes et al. 2022)",
                                  source="literature", min=0.0)
    variance_eps: float = param(1e-4, "VICReg epsilon inside sqrt(var + eps) (Bardes et al. 2022)",
                                source="literature", min=0.0)
    pair_sampling: str = param(
        "independent", "how (t1, t2) pairs of eq 2-4 are drawn: independent = a second sampled batch; permutation = "
        "a within-batch permutation", source="literature", choices=("independent", "permutation"),
        details="The paper does not say; independent follows Botteghi et al. 2021, the continuous-action priors "
        "the paper cites as [22].")
    causality_variant: str = param(
        "paper", "eq 4 as written, over every pair (paper), or only over pairs with different rewards "
        "(reward_masked, Jonschkowski & Brock 2015)", source="paper", choices=("paper", "reward_masked"))
    final_dynamics_epochs: int = param(
        20, "after the last round, epochs of eq 6-8 fitting each client's F_phi to its frozen exported encoder "
        "E_theta^(R); 0 = export as trained", min=0,
        paper=0, details="F_phi trained against the pre-aggregation local encoder and never met the exported one "
        "(what 20 and 50 gave: docs/experiments/validity-2026-12-15.md).")
    weight_dynamics: float = param(1.0, "w_dyn in eq 8", min=0.0)
    weight_wrong_action: float = param(1.0, "w_wa in eq 8; 0.1 with dynamics_form = residual, where at T 0.1 a "
                                       "weight of 1 outweighs eq 6 (docs/experiments/settings.md)", min=0.0)
    contrastive_temperature: float = param(0.1, "temperature T of the wrong-action loss (eq 7)", min=1e-8)
    contrastive_eps: float = param(1e-6, "epsilon inside the log of eq 7 for numerical stability", min=0.0)
    wrong_action_cosine: str = param(
        "absolute", "vectors whose cosines eq 7 compares: absolute = z_hat(s, a) and z(s') (eq 7 as written); "
        "displacement = each minus z(s)", source="paper",
        choices=("absolute", "displacement"), details="displacement compares the predicted change with the actual "
        "one, which does not vanish when a step moves z by a small fraction of its norm "
        "(fdrl.representation.dynamics).")
    output_norm: str = param(
        "none", "normalisation of z(s) and z(s, a) at the outputs of E_theta and F_phi (none = section 4.1's raw "
        "MLP outputs)", source="paper", choices=("none", "avg_l1", "layer_norm"),
        details="Bounded embeddings for eq 1-8 and TD3. avg_l1 = x / max(mean |x|, 1e-8) over the features, TD7's "
        "AvgL1Norm (Fujimoto et al. 2023, sfujim/TD7, which applies it to z_s only); layer_norm = LayerNorm without "
        "affine parameters (eps 1e-5; MR.Q, Fujimoto et al. 2025).")
    dynamics_target: str = param(
        "online", "encoder giving eq 6-8's target z(s'): online = current E_theta, stop-gradient (section 3.4.1); "
        "ema = an EMA target encoder", source="paper", choices=("online", "ema"), details="ema: a stop-gradient "
        "target encoder, an exponential moving average of E_theta at rate target_ema_tau per step (MR.Q's target "
        "encoder); local client state, never sent or aggregated.")
    target_ema_tau: float = param(
        0.01, "with dynamics_target = ema: target <- (1 - tau) target + tau E_theta after every optimiser step",
        min=0.0, max=1.0, details="0.01: a horizon of ~100 steps, a few per cent of a round; TD3's Polyak 0.005 is "
        "the same rule.")
    dynamics_shapes_encoder: bool = param(
        False, "true = eq 6-8's gradient also reaches E_theta through z(s), as TD7's SALE; false = stop-gradient "
        "(section 3.4.1)", source="paper", details="The target z(s') stays stop-gradient either way.")
    wrong_action_form: str = param(
        "paper", "wrong-action term of eq 8: paper = eq 7 (chance ln 2); infonce = InfoNCE over K wrong actions "
        "(chance ln(K + 1))", source="paper", choices=("paper", "infonce"),
        details="infonce = -log softmax over the K + 1 predictions z_hat(s, a), z_hat(s, a~_1..K) of their cosine "
        "with z(s') / T, the true one's entry; the K wrong actions of row i are those of rows sigma(i), ..., "
        "sigma^K(i) of its minibatch, sigma the step's random B-cycle (K distinct rows, never i).")
    wrong_action_count: int = param(
        7, "K, the wrong actions per sample of wrong_action_form = infonce (fewer than batch_size)", min=1,
        details="7: chance ln 8 = 2.08, so an inactive term is plain against eq 7's ln 2 = 0.69.")
    observation_std_floor: float = param(
        0.0, "if > 0, standardise observations per client with std floored at this value; 0 = raw "
        "observations as in the paper", source="paper", min=0.0,
        details="Section 4.1: E_theta maps \"the raw state\"; a floor avoids amplifying near-constant dims.")
    fingerprint_batches: int = param(50, "validation batches averaged into summary e_i (section 4.1)", source="paper",
                                     min=1)
    fingerprint_batch_size: int = param(64, "size of each fingerprint batch", source="paper", min=1)
    compile: str = param(
        "auto", "training step: off = eager; on = the whole step under torch.compile; auto = on for embedded runs of "
        ">= compile_min_steps steps per stack", choices=("off", "on", "auto"), effect="rounding",
        details="off is bit-identical across stacks and engines. on needs a C++ compiler and a compile before the "
        "first step; it equals eager only to float rounding, still deterministic per seed, and is faster per step "
        "at the paper's size (docs/experiments/settings.md). auto compiles where a C++ compiler exists (the "
        "paper's sizes: yes; smoke and demo: no).")
    compile_min_steps: int = param(20_000, "optimiser steps per stack from which compile = auto compiles (enough "
                                   "steps for the per-step saving to repay the compile)", min=1, effect="rounding")


@section
class FederationSection:
    """Federated aggregation (section 3.4.2, eq 9-14) and the engines that run it."""

    rounds: int = param(100, "federated rounds R", source="paper", min=1)
    similarity_temperature: float = param(
        1.0, "T of eq 12's softmax over the similarity scores (in units of the round's std of sim_i under zscore); "
        "the paper gives no value", min=1e-8,
        details="With similarity_normalisation = zscore, 1 gives a client one std above the mean e times the "
        "weight of an average one; with none it is eq 12's T on raw cosines, which lie close to 1, so only a small "
        "T (configs/paper.toml: 0.01) keeps the weights selective (the choice: "
        "docs/experiments/validity-2026-12-15.md).")
    uniform_mix: float = param(0.5, "alpha of eq 12: weight of the similarity softmax vs the uniform prior 1/N",
                               min=0.0, max=1.0)
    global_mix: float = param(1.0, "alpha of eq 14: 1 = overwrite local theta by the global one (FedAvg), "
                              "0 = keep local", min=0.0, max=1.0)
    share_dynamics: bool = param(False, "also aggregate F_phi; the paper aggregates theta of the state encoder "
                                 "z(s; theta_i) only (Algorithm 1, lines 4 and 10)", source="paper",
                                 details="FedAvg in section 4.2: \"client state encoder parameters are "
                                 "aggregated\".")
    similarity_normalisation: str = param(
        "zscore", "scores fed to eq 12's softmax: none = sim_i as written (eq 12 exactly); zscore = (sim_i - mean) / "
        "std over the round's clients", choices=("none", "zscore"), paper="none",
        details="With zscore T counts in units of that round's spread and one T serves any spread of the cosines "
        "(docs/experiments/validity-2026-12-15.md).")
    pretrain_per_seed: bool = param(
        True, "RL seed k of fdrl/fedavg/centralized uses representations pretrained with seed k; false = one "
        "pretraining for all RL seeds", details="All seeds pretrain in one batched job, so a seed's std covers the "
        "whole pipeline as local's does; false is the cheaper reading of the paper.")
    engine: str = param("embedded", "embedded (in-process, fast) or flower (Flower simulation engine)",
                        choices=("embedded", "flower"), effect="execution")
    client_timeout_s: float = param(600.0, "seconds the server waits for a client's reply in a round (a fault "
                                    "limit, not a setting of the experiment)", min=1.0, effect="execution",
                                    details="Rounds whose clients reply in time are bit-identical for any value; a "
                                    "client past it is left out of that round and its round log says so.")
    update_norm_bound: float = param(0.0, "if > 0, reject a client update whose L2 distance from the last "
                                     "global encoder exceeds this bound; 0 = no bound (the paper has none)", min=0.0,
                                     paper=0.0)
    embedded_workers: int = param(
        0, "processes the embedded engine splits the clients over (one batched stack and one torch thread each); "
        "0 = auto", min=0, effect="execution",
        details="Results are bit-identical for any value. auto: one per usable CPU core, at most one per client, for "
        "CPU runs of >= auto_workers_min_steps planned steps per stack, else 1 (on a machine busy with other work "
        "set 1: the workers would wait for cores; docs/experiments/settings.md).")
    auto_workers_min_steps: int = param(5_000, "planned optimiser steps per stack from which embedded_workers = 0 "
                                        "starts worker processes (below it a worker's start costs more than it "
                                        "saves)", min=1,
                                        effect="execution")
    client_cpus: int = param(1, "CPUs per virtual client in the Flower simulation engine (Ray); more than the "
                             "machine has hangs Ray, so it is capped at the machine's count", min=1, effect="execution")
    client_gpus: float = param(
        0.0, "GPU share per virtual client in the Flower simulation engine where the clients train on cuda; 0 = auto",
        min=0.0, max=1.0, effect="execution",
        details="Applies with run.device = cuda, or auto on a machine with a GPU; ignored on the CPU. auto: "
        "1 / ceil(clients / GPUs) rounded down to Ray's 0.0001, so that all clients of a round fit on the machine's "
        "GPUs at once (7 clients on one GPU: 0.1428 each).")


@section
class RLSection:
    """Downstream TD3 with frozen embeddings (section 3.5, 4.1, Algorithm 2)."""

    tasks: list[str] = param([], "tasks that train TD3 downstream, each one of run.tasks (task or set names, as "
                             "run.tasks); empty = all of run.tasks", paper=[],
                             details="Every client still pretrains. The paper trains every client's task (section "
                             "4.3).")
    total_steps: int = param(200_000, "environment steps per (method, task, seed) (section 4.1)", source="paper", min=1)
    seeds: int = param(3, "independent RL seeds per (method, task) (section 4.1: \"three independent random seeds\")",
                       source="paper", min=1)
    first_seed: int = param(
        0, "index of the first RL seed: agents first_seed .. first_seed + rl.seeds - 1 (a study's split chunk)",
        min=0, effect="execution", details="Agent k's seeds and encoders depend only on its index k "
        "(fdrl.rl.train.agent_seed, fdrl.layout.encoder_seed), so seeds 3-4 run alone equal seeds 3-4 of a 5-seed run "
        "bit for bit; `fdrl study` sets it on the chunks of study.seeds_per_chunk.")
    hidden: list[int] = param([256, 256], "hidden layers of the actor (section 4.1: two of 256) and of each critic",
                              source="paper", min=1, details="Critics \"following the TD3 formulation\": 2x256 as in "
                              "Fujimoto's reference implementation sfujim/TD3; the 2018 paper had 400-300.")
    gamma: float = param(0.99, "discount factor", source="paper", min=0.0, max=1.0)
    tau: float = param(0.005, "Polyak coefficient of the target networks", source="paper", min=0.0, max=1.0)
    policy_delay: int = param(2, "critic updates per actor and target update", source="paper", min=1)
    batch_size: int = param(256, "TD3 minibatch size", source="paper", min=1)
    exploration_noise: float = param(0.2, "std of Gaussian exploration noise on actions", source="paper", min=0.0)
    target_noise: float = param(0.2, "std of target policy smoothing noise (Fujimoto et al. 2018)", min=0.0,
                                source="literature")
    target_noise_clip: float = param(0.5, "clip of the target smoothing noise (Fujimoto et al. 2018)",
                                     source="literature", min=0.0)
    learning_rate: float = param(3e-4, "Adam learning rate of actor and critics (Fujimoto's reference "
                                 "implementation sfujim/TD3, with 2x256 networks and batch 256; the 2018 paper used "
                                 "1e-3)", source="literature", min=0.0)
    actor_preactivation_penalty: float = param(
        0.1, "lambda of lambda * mean(u^2) added to the actor loss, u = the actor's pre-tanh output (0 = TD3 as "
        "written)", min=0.0, paper=0.0,
        details="Keeps the actor's tanh from saturating, where that action dimension stops learning "
        "(docs/rl.md; learning checks: docs/experiments/rl-learning-checks.md).")
    learning_starts: int = param(5_000, "uniform-random warm-up steps before the policy acts and updates", min=0)
    buffer_size: int = param(1_000_000, "replay buffer capacity (Fujimoto et al. 2018)", source="literature", min=1)
    parallel_methods: int = param(
        0, "methods whose train stages run at once (`fdrl train`, `fdrl run`), one worker process each; 0 = auto",
        min=0, effect="execution", details="auto: one per usable CPU core, at most one per method, on the CPU (1 on "
        "a GPU). Results are identical for any value (each method is its own trainer).")
    env_workers: int = param(
        0, "processes that step the agents' training and evaluation environments; 1 = in the trainer's own process; "
        "0 = auto",
        min=0, effect="execution", details="gymnasium's AsyncVectorEnv, each step's results in shared memory "
        "(fdrl.rl.vecenv). auto: 1 on the CPU, where rl.parallel_methods already gives each core a trainer "
        "(docs/scaling.md), one per usable core but the trainer's on a GPU. Results are identical for any value.")
    overlap_env_update: bool = param(
        True, "step the environments while a TD3 update that leaves the actor unchanged runs; results identical to "
        "off", effect="execution", details="On policy_delay - 1 of every policy_delay updates, act and start the "
        "next environment step before computing the update, so that env workers (or, on a GPU, this process) step "
        "MuJoCo while the update runs; every random draw keeps its order and the stored transitions are identical "
        "to off (docs/scaling.md).")
    reward_scale: float = param(
        1.0, "multiplier on rewards stored in the replay buffer (1 = TD3 as written)", min=0.0,
        paper=1.0, details="Adam's steps do not scale with the reward, so a smaller scale changes little "
        "(docs/experiments/rl-learning-checks.md).")
    eval_every: int = param(5_000, "steps between evaluations: the paper does not state it; inferred from Table 2 "
                            "(40 checkpoints in 200,000 steps)", source="inferred", min=1,
                            details="Table 2's AUC Std = 28.0 x Mean Seed Std in every row means 28 checkpoints = "
                            "70% of 40, i.e. one every 5,000 of 200,000 steps.")
    eval_episodes: int = param(10, "episodes of the deterministic policy per evaluation", min=1)
    checkpoint_every: int = param(20_000, "steps between checkpoints of agents, optimisers, buffers and RNGs", min=1,
                                  effect="execution")
    precision: str = param("fp32", "matmul precision of TD3 updates: fp32, bf16 (torch.autocast) or auto (bf16 only "
                           "where a one-time probe shows it faster)", choices=("fp32", "bf16", "auto"),
                           details="Acting and evaluation stay fp32. auto: a probe matmul on the run's device "
                           "(fdrl.devices.resolve_precision); bf16 where the probe shows it slower runs with a "
                           "one-line warning in the run's log (much slower on a CPU without bf16 instructions); bf16 "
                           "is not yet shown to learn as fp32 does (docs/experiments/rl-throughput.md, "
                           "rl-learning-checks.md).")
    update_graph: str = param(
        "off", "how the TD3 update runs (fdrl.rl.graph): off = eagerly; compile = under torch.compile; cudagraph = "
        "replayed CUDA graphs (GPU only)", choices=("off", "compile", "cudagraph"),
        effect="rounding", details="compile runs the update as one function of fixed tensors (static shapes, Adam "
        "and Polyak inside) under torch.compile (inductor; on a GPU mode reduce-overhead, i.e. with CUDA graphs; "
        "needs a C++ compiler on the CPU, where compiling takes minutes, docs/scaling.md); cudagraph records that "
        "function's eager kernels once into CUDA graphs and replays them. compile equals off to float rounding "
        "(tests/test_update_graph.py), the function run eagerly equals off bit for bit; local stays eager (its "
        "encoder trains on offline rows).")
    device_sampling: bool = param(
        False, "draw minibatch indices and target smoothing noise on the device (counter-based) instead of from the "
        "numpy generator; changes results", details="A counter-based function of the agent's seed and update number "
        "(fdrl.rl.sampling: no generator state, no host-to-device copy, inside the update's graph): the same "
        "distributions, other numbers. Warm-up actions, exploration noise and local's offline rows stay on the "
        "host generator.")
    terminate_on_success: bool = param(False, "end a training episode at its first success and treat it as "
                                       "terminal in the TD target (MetaWorld's optional termination)", paper=False,
                                       details="The paper's episodes are \"capped at 500 environment steps\" "
                                       "(section 4.1).")
    replay_offline: bool = param(
        False, "write each agent's task's offline training split into its replay buffer before the first step (the "
        "paper's buffer starts empty)", paper=False,
        details="The `fdrl collect` dataset its encoders pretrained on (random and noisy-expert episodes), rewards "
        "scaled by rl.reward_scale like every row, for every method alike (raw too: the data is the client's own); "
        "Algorithm 2's buffer starts empty. A protocol change for tasks whose exploration never reaches success, "
        "e.g. drawer-open (docs/experiments/drawer-open-2026-12-15.md).")
    standardise_embeddings: bool = param(
        False, "pretrained methods only: rescale frozen z(s) and z(s, a) to mean 0 and std 1 per dimension over the "
        "task's offline training split", paper=False,
        details="The `fdrl collect` rows, read with the frozen encoder once before the first step and folded into "
        "E_theta's and F_phi's weights, so TD3's extra inputs are on the state's scale; off = the embeddings as the "
        "encoder outputs them (Algorithm 2), which sit far from the origin "
        "(docs/experiments/embedding-scale-2026-12-21.md). Needs F_phi's paper form (representation.dynamics_form).")
    input_layout: str = param(
        "concat", "what TD3 reads beside a representation: concat = Algorithm 2's [s, z]; sale = TD7's normalised "
        "raw projection beside z", choices=("concat", "sale"), paper="concat",
        details="concat: actor [s, z(s)], critics [s, a, z(s), z(s, a)]. sale: TD7's layout (Fujimoto et al. 2023, "
        "sfujim/TD7), a learned linear projection of the raw input normalised by AvgL1Norm beside z: actor "
        "[AvgL1Norm(W s), z(s)], critics [AvgL1Norm(W [s, a]), z(s, a), z(s)] (W of width rl.hidden[0]). For methods "
        "with a representation; the sale method always reads sale's layout, raw reads s.")
    eval_stop_at_success: bool = param(
        False, "end each evaluation episode at its first success (the success metric is unchanged; evaluation is "
        "cheaper)", paper=False,
        details="Success counts at any step, so success rates are the same; the return column then sums the rewards "
        "up to and including that step, so it is not comparable with runs that evaluate full episodes.")
    encoder_training: str = param(
        "frozen", "pretrained methods' encoders during RL: frozen = Algorithm 2; decoupled = trained on the replay by "
        "eq 1-8 only, TD3 reading fixed copies", source="paper", paper="frozen", effect="result",
        choices=("frozen", "decoupled"),
        details="decoupled (issue 28 item 3c; TD7's decoupled design, Fujimoto et al. 2023, sfujim/TD7): the exported "
        "E_theta and F_phi of fdrl, fedavg and centralized are the initialisation; before every TD3 update one Adam "
        "step (representation.learning_rate) on L_state + L_SA (eq 1-8 with the representation section's settings, "
        "as pretraining) of replay rows: the update's minibatch as (s, a, r, s'), a second batch for the pairs of eq "
        "2-4 (representation.pair_sampling) and wrong actions from a derangement of the minibatch; no actor or "
        "critic gradient reaches them. Actor and critics read fixed copies refreshed every rl.encoder_refresh_every "
        "updates (the mechanism of sale, fdrl.rl.encoder_training); every loss term is logged. raw, local and sale "
        "ignore the key (no encoder, end to end, its own encoders); the update stays eager under rl.update_graph. "
        "Cost per update: the encoder step (E_theta on four state batches, F_phi, their backward and Adam, a second "
        "replay batch drawn); the networks read the fixed copies as a frozen run reads its encoder (docs/rl.md; "
        "timings in docs/experiments/rl-throughput.md).")
    encoder_refresh_every: int = param(
        250, "sale and rl.encoder_training = decoupled: updates between refreshes of the fixed encoder copies that "
        "actor and critics read (TD7's target_update_rate)", source="literature", min=1,
        details="fixed target <- fixed <- current.")
    sale_latent_dim: int = param(256, "sale: dimension of z_s and z_sa (TD7's zs_dim)", source="literature", min=1)
    sale_encoder_hidden: list[int] = param([256, 256], "sale: hidden layers of the encoders f and g (TD7's enc_hdim, "
                                           "two hidden layers each)", source="literature", min=1)
    sale_encoder_activation: str = param("elu", "sale: hidden activation of f and g (TD7's enc_activ)",
                                         source="literature", choices=("elu", "relu"))
    sale_critic_activation: str = param("elu", "sale: hidden activation of the critics (TD7's critic_activ; the "
                                        "actor keeps ReLU, TD7's actor_activ)", source="literature",
                                        choices=("elu", "relu"))
    sale_learning_rate: float = param(3e-4, "sale: Adam learning rate of the encoders (TD7's encoder_lr)",
                                      source="literature", min=0.0)
    local_replay_fraction: float = param(
        0.0, "local baseline only: fraction of its representation minibatch drawn from the agent's replay buffer "
        "instead of the offline dataset", min=0.0, max=1.0,
        details="Of the representation.batch_size rows for eq 1-8. 0 = every row offline, as section 4.2's 'all "
        "baselines use the same offline datasets' (the pretrained encoders saw only those rows); > 0 also fits the "
        "encoder to the states the agent's own policy visits.")


@section
class ReportSection:
    """Evaluation and report (section 4.3-4.5)."""

    stability_window: float = param(0.7, "fraction of checkpoints in the stability window (section 4.4: \"the first "
                                    "70% of evaluation checkpoints\")",
                                    source="paper", min=0.0, max=1.0, effect="report")
    std_ddof: int = param(0, "delta degrees of freedom of the std across seeds", min=0, max=1, effect="report")
    ci_method: str = param("t", "95% CI of the mean curve: t (Student) or bootstrap", choices=("t", "bootstrap"),
                           effect="report")
    saturation_threshold: float = param(95.0, "a task is saturated when every method reaches this success (%) "
                                        "within the first quarter of checkpoints", min=0.0, max=100.0, effect="report")
    bootstrap_samples: int = param(2000, "bootstrap resamples for report.ci_method=bootstrap, Table 2's F-DRL vs "
                                   "FedAvg intervals and rliable's IQM intervals", min=100,
                                   effect="report", details="rliable defaults to 50000; fewer keeps the report "
                                   "fast.")


@section
class Config:
    """The whole configuration of one run."""

    run: RunSection = Field(default_factory=RunSection)
    collect: CollectSection = Field(default_factory=CollectSection)
    representation: RepresentationSection = Field(default_factory=RepresentationSection)
    federation: FederationSection = Field(default_factory=FederationSection)
    rl: RLSection = Field(default_factory=RLSection)
    report: ReportSection = Field(default_factory=ReportSection)


def _shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, so that an error about a huge value stays one short line."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit - 20]}...({len(text)} characters)"


def check_method(method: str, allowed: tuple[str, ...] = METHODS, stage: str = "training") -> str:
    """``method`` if ``stage`` knows it (``allowed``), else a one-line ``ConfigError`` naming the nearest valid one."""
    if method not in allowed:
        hint = did_you_mean(method, allowed)
        raise ConfigError(f"method {method!r} has no {stage} stage{hint}; choose one of {', '.join(allowed)}")
    return method


def downstream_tasks(config: Config) -> list[str]:
    """The tasks that train TD3 (``rl.tasks``, in ``run.tasks`` order; empty = every client)."""
    return [t for t in config.run.tasks if t in config.rl.tasks] if config.rl.tasks else list(config.run.tasks)


# ----------------------------------------------------------------------------- deviations from the paper


@dataclass(frozen=True)
class Setting(KeySpec):
    """One config key in force: its ``KeySpec`` (``paper`` is ``NOT_IN_PAPER`` where the paper has none) and value."""

    value: Any = None

    @property
    def of_the_method(self) -> bool:
        """Whether the key can change results (``effect`` result); execution, rounding and report keys cannot."""
        return self.effect == "result"


@dataclass(frozen=True)
class Deviations:
    """What a config does that the paper does not say (``deviations``)."""

    differs: list[Setting]
    """every key whose value differs from the paper's value."""
    open: list[Setting]
    """every key the paper leaves open (no ``paper`` value), with the value in force and its source."""

    @property
    def method_differs(self) -> list[Setting]:
        """The deviations of the method: ``differs`` without the execution, rounding and report keys."""
        return [s for s in self.differs if s.of_the_method]


def _effective(config: Config, key: str, value: Any) -> Any:
    """The value a key means for the run: ``rl.tasks`` listing every client means the same as empty; the order
    of ``run.methods`` means nothing (each method is its own pretraining and trainer), so it is compared in
    ``METHODS`` order."""
    if key == "rl.tasks":
        tasks = downstream_tasks(config)
        return [] if tasks == list(config.run.tasks) else tasks
    if key == "run.methods":
        return [m for m in METHODS if m in value]
    return value


def settings(config: Config) -> list[Setting]:
    """Every ``section.key`` of ``config`` with its value, the paper's value, source and effect."""
    out = []
    for key, spec in key_specs().items():
        section_name, _, name = key.partition(".")
        value = _effective(config, key, getattr(getattr(config, section_name), name))
        out.append(Setting(**vars(spec), value=value))
    return out


def deviations(config: Config) -> Deviations:
    """Every key in force whose value differs from the paper's, and every key the paper leaves open.

    Generated from the fields' ``paper``/``source`` metadata, never by hand: ``--preset paper`` has no
    ``differs`` of the method. Keys with effect execution/rounding/report never change results
    (``Setting.of_the_method`` is False): listed, they are not deviations of the method.
    """
    all_settings = settings(config)
    differs = [s for s in all_settings if s.paper is not NOT_IN_PAPER and s.value != s.paper]
    return Deviations(differs, [s for s in all_settings if s.paper is NOT_IN_PAPER])


def format_value(value: Any) -> str:
    """A value as it is written in TOML (``not in the paper`` for ``NOT_IN_PAPER``)."""
    return repr(value) if value is NOT_IN_PAPER else _toml_value(value)


# ----------------------------------------------------------------------------- the keys


def _sections() -> dict[str, type]:
    return {name: info.annotation for name, info in Config.__pydantic_fields__.items()}


def key_specs() -> dict[str, KeySpec]:
    """Every ``section.key``, in config order, with what its field declares (``param``'s arguments)."""
    specs = {}
    for section_name, cls in _sections().items():
        for name, info in cls.__pydantic_fields__.items():
            spec = next(m for m in info.metadata if isinstance(m, KeySpec))
            key = f"{section_name}.{name}"
            specs[key] = dataclasses.replace(spec, key=key, annotation=info.annotation,
                                             default=info.get_default(call_default_factory=True))
    return specs


def valid_keys() -> list[str]:
    """Every ``section.key`` a config accepts."""
    return list(key_specs())


# ----------------------------------------------------------------------------- validation errors, loading


def _unknown_key(key: str) -> ConfigError:
    nearest = difflib.get_close_matches(key, valid_keys(), n=1, cutoff=0.5)
    hint = f"; did you mean {nearest[0]}?" if nearest else "; see docs/hyperparameters.md for valid keys"
    return ConfigError(f"unknown config key {key}{hint}")


_KINDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _config_error(exc: ValidationError, section_name: str = "") -> ConfigError:
    """The first error of a pydantic ``ValidationError`` as one line naming the key and the fix."""
    error = exc.errors(include_url=False)[0]
    loc = (section_name,) * bool(section_name) + tuple(str(part) for part in error["loc"])
    kind, value = error["type"], error.get("ctx", {}).get("value", error["input"])
    if len(loc) == 1 and isinstance(value, Mapping) and value:
        loc += (str(next(iter(value))),)  # an unknown section: name its first key
    spec = key_specs().get(".".join(loc[:2]))
    if spec is None:
        return _unknown_key(".".join(loc))
    is_list = isinstance(spec.default, list)
    item = spec.annotation.__args__[0] if is_list else spec.annotation
    what, key = _KINDS.get(item, "a value"), f"config key {spec.key}"
    value = float(value) if item is float and type(value) is int else value
    if kind in ("greater_than_equal", "below_min") and spec.min is not None:
        return ConfigError(f"{key} = {_shown(value)} is below its minimum {spec.min}; set {what} >= {spec.min}")
    if kind in ("less_than_equal", "above_max") and spec.max is not None:
        return ConfigError(f"{key} = {_shown(value)} is above its maximum {spec.max}; set {what} <= {spec.max}")
    if kind in ("greater_than_equal", "less_than_equal", "above_max"):
        return ConfigError(f"{key} = {_shown(value)} does not fit in 64 bits; set an integer of at most {INT64_MAX}")
    if kind == "finite_number":
        return ConfigError(f"{key} = {_shown(value)} is not a finite number; set {what} in [{spec.min}, {spec.max}]")
    if kind == "not_a_choice":
        hint = did_you_mean(str(value), spec.choices or ())
        return ConfigError(f"{key} = {_shown(value)} is not one of {', '.join(map(str, spec.choices or ()))}{hint}")
    if is_list:
        return ConfigError(f"{key} must be a list of {item.__name__}, got {_shown(error['input'])}; write e.g. "
                           f"--set {spec.key}=a,b or {spec.key} = [...] in TOML")
    return ConfigError(f"{key} must be {what}, got {_shown(value)}")


_CONFIG = TypeAdapter(Config)


def set_value(config: Config, key: str, value: Any) -> None:
    """Set ``section.key`` to ``value`` (validated by the section's model on assignment)."""
    if key not in key_specs():
        raise _unknown_key(key)
    section_name, _, name = key.partition(".")
    try:
        setattr(getattr(config, section_name), name, value)
    except ValidationError as exc:
        raise _config_error(exc, section_name) from None


def _merge(data: dict[str, dict[str, Any]], mapping: dict[str, Any], origin: str) -> None:
    for section_name, body in mapping.items():
        if not isinstance(body, dict):
            raise ConfigError(f"{origin}: top-level key {section_name} must be a [section] table; "
                              f"valid sections: {', '.join(_sections())}")
        data.setdefault(section_name, {}).update(body)


def _check_consistency(config: Config) -> None:
    config.run.tasks = resolve_tasks(config.run.tasks, "run.tasks")  # set names -> their tasks; names checked
    config.rl.tasks = resolve_tasks(config.rl.tasks, "rl.tasks")
    if not config.run.tasks:
        raise ConfigError(f"run.tasks is empty; choose a set ({', '.join(TASK_SETS)}) or MetaWorld v3 task names")
    if not config.run.methods:
        raise ConfigError("run.methods is empty; choose at least one of: " + ", ".join(METHODS))
    if len(set(config.run.methods)) != len(config.run.methods):
        raise ConfigError("run.methods lists a method twice; list each method once")
    for method in config.run.methods:
        if method not in METHODS:
            raise ConfigError(f"run.methods lists unknown method {_shown(method)}{did_you_mean(method, METHODS)}; "
                              f"valid methods: {', '.join(METHODS)}")
    for task in config.rl.tasks:
        if task not in config.run.tasks:
            raise ConfigError(f"rl.tasks lists {_shown(task)}, which is not a client (run.tasks: "
                              f"{', '.join(config.run.tasks)}); every downstream task must be a client")
    rep = config.representation
    if rep.wrong_action_form == "infonce" and rep.wrong_action_count >= rep.batch_size:
        raise ConfigError(f"representation.wrong_action_count={rep.wrong_action_count} needs fewer wrong actions than "
                          f"representation.batch_size={rep.batch_size} (they are other rows of the minibatch); "
                          f"lower the count or raise the batch size")
    if config.collect.random_episodes + config.collect.expert_episodes < 2:
        raise ConfigError("collect.random_episodes + collect.expert_episodes must be at least 2 "
                          "(one training and one validation episode)")


def available_presets() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def load_config(
    preset: str | None = None,
    overrides: Iterable[str] | Mapping[str, Any] = (),
    file: Path | None = None,
    text: str | None = None,
) -> Config:
    """Defaults, then a preset (``configs/<preset>.toml``), a config file or config ``text`` (TOML, e.g. what
    ``to_toml`` wrote and a Flower message carries), then ``overrides``: ``key=value`` strings (``--set``) or a
    mapping of ``section.key`` to value (the CLI's flags), validated by the model as one."""
    if sum(x is not None for x in (preset, file, text)) > 1:
        raise ValueError("load_config takes one of preset, file and text")
    data: dict[str, dict[str, Any]] = {}
    if preset is not None:
        path = CONFIG_DIR / f"{preset}.toml"
        if not path.is_file():
            presets = available_presets()
            raise ConfigError(f"unknown preset {preset!r}{did_you_mean(preset, presets)}; valid presets: "
                              f"{', '.join(presets)}")
        file = path
    if file is not None:
        _merge(data, read_toml(file), str(file))
    if text is not None:
        _merge(data, parse_toml(text, "the config text"), "the config text")
    for key, value in overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides):
        section_name, _, name = key.partition(".")
        if not name:
            raise _unknown_key(key)
        data.setdefault(section_name, {})[name] = value
    try:
        config = _CONFIG.validate_python(data)
    except ValidationError as exc:
        raise _config_error(exc) from None
    _check_consistency(config)
    return config


def parse_override(item: str) -> tuple[str, Any]:
    """``section.key=value`` (``--set``) as (key, value): the value parsed as a TOML scalar or array, else a string."""
    key, sep, value = item.partition("=")
    if not sep:
        raise ConfigError(f"override {item!r} is not key=value; write e.g. --set rl.total_steps=50000")
    try:
        return key.strip(), tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value.strip()


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning a syntax error into a one-line ``ConfigError``."""
    try:
        text = Path(path).read_bytes().decode()  # as tomllib.load reads it
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    return parse_toml(text, f"config file {path}")


def parse_toml(text: str, origin: str) -> dict[str, Any]:
    """``tomllib.loads`` with a syntax error as a one-line ``ConfigError`` naming ``origin``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin} is not valid TOML ({exc}); fix the syntax") from None


def to_dict(config: Config) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(config)


def to_toml(config: Config) -> str:
    """The resolved config as TOML text (what ``config.toml`` in the run directory holds)."""
    return tomli_w.dumps(to_dict(config))


def _toml_value(value: Any) -> str:
    """A value as inline TOML (a list on one line)."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = "):-1]


def _eager(config: Config) -> bool:
    return config.representation.compile == "off"


def _fixed_threads(config: Config) -> bool:
    return config.run.torch_threads > 0


EXECUTION_IF: dict[str, tuple[Callable[[Config], bool], str]] = {
    "federation.engine": (_eager, "representation.compile = off"),
    "federation.embedded_workers": (_eager, "representation.compile = off"),
    "federation.auto_workers_min_steps": (_eager, "representation.compile = off"),
    "rl.parallel_methods": (_fixed_threads, "run.torch_threads > 0"),
    "run.executor": (_fixed_threads, "run.torch_threads > 0"),
}
"""``execution`` keys that are bit-identical only under a condition, else ``rounding``. The federation keys
decide how clients are grouped into stacks and processes, and ``representation.compile = auto`` decides per stack
(a Flower client compiles only with ``on``), so a change can swap a compiled step for an eager one. With
``run.torch_threads = 0`` (all cores) the train stage runs all cores in this process but one thread per method
worker (and a Ray task as many as it requested CPUs), and RL is not bitwise independent of the thread count
(docs/reliability.md)."""


@dataclass(frozen=True)
class Change:
    """One config key whose value differs between two configs, and what the difference does to a run."""

    key: str
    old: Any
    new: Any
    effect: str

    def __str__(self) -> str:
        return f"{self.key} = {_toml_value(self.old)} -> {_toml_value(self.new)}"


def key_effect(key: str, old: Config, new: Config) -> str:
    """What changing ``section.key`` from ``old`` to ``new`` does: ``param``'s ``effect``, except that an
    ``EXECUTION_IF`` key is ``rounding`` unless both configs meet its condition."""
    effect = key_specs()[key].effect
    if key in EXECUTION_IF and not (EXECUTION_IF[key][0](old) and EXECUTION_IF[key][0](new)):
        return "rounding"
    return effect


def config_changes(old: Config, new: Config) -> list[Change]:
    """Every key whose (parsed) value differs from ``old`` to ``new``, in config order, with its effect."""
    changes = []
    old_values, new_values = to_dict(old), to_dict(new)
    for section, body in new_values.items():
        for name, value in body.items():
            before = old_values[section][name]
            if before != value:
                key = f"{section}.{name}"
                changes.append(Change(key, before, value, key_effect(key, old, new)))
    return changes


def hyperparameters_markdown() -> str:
    """The table of every config key, default, source and meaning (``docs/hyperparameters.md``)."""
    out = ["# Hyperparameters", "", KEYS_EXPLAINED]
    specs = key_specs()
    for section_name, cls in _sections().items():
        out += [f"## `{section_name}`", "", (cls.__doc__ or "").strip(), "",
                "| key | default | source | paper | effect | meaning |", "|---|---|---|---|---|---|"]
        keys = [spec for key, spec in specs.items() if key.startswith(f"{section_name}.")]
        for spec in keys:
            paper = ("" if spec.paper is NOT_IN_PAPER else "=" if spec.paper == spec.default and
                     spec.source == "paper" else f"`{_toml_value(spec.paper)}`")
            effect = spec.effect
            if spec.key in EXECUTION_IF:
                effect += f" if {EXECUTION_IF[spec.key][1]}, else rounding"
            default, meaning = _toml_value(spec.default), spec.help.replace("|", "\\|")
            out.append(f"| `{spec.key}` | `{default}` | {spec.source} | {paper} | {effect} | {meaning} |")
        details = [f"- `{spec.key}`: {spec.details}" for spec in keys if spec.details]
        out += ["", *details] if details else []
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    import sys

    sys.stdout.write(hyperparameters_markdown())
