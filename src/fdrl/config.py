"""Typed configuration of every stage, in one place.

Each field is one documented meaning with its default beside it. ``source`` says where the default
comes from: ``paper`` (a value the F-DRL paper states), ``inferred`` (a value the paper implies without
stating it, e.g. 40 evaluations from Table 2's numbers; the reasoning is in ``help``), ``literature``
(from the work cited in ``help``) or ``ours`` (a value the paper leaves open, with the reason in ``help``).
``paper`` on a field is the paper's value (or, for an algorithm it names, the algorithm as written) where it
has one; ``deviations`` lists every key of a config whose value differs from it and every key the paper
leaves open. ``docs/hyperparameters.md`` is generated from these fields (``python -m fdrl.config`` prints
it) and a test keeps it in sync.

Presets live in ``configs/<name>.toml`` and override the defaults; ``--set section.key=value``
overrides a preset. Unknown keys, wrong types and out-of-range values are one-line ``ConfigError``s.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdrl.envs import PAPER_TASKS, TASK_SETS, resolve_tasks
from fdrl.errors import ConfigError

TASKS: tuple[str, ...] = PAPER_TASKS
"""The paper's seven MetaWorld v3 tasks (section 4.1), one federated client each (``run.tasks``' default)."""

PRETRAIN_METHODS: tuple[str, ...] = ("fdrl", "fedavg", "centralized")
"""Methods with a federated/pooled representation pretraining stage (section 4.2)."""

METHODS: tuple[str, ...] = (*PRETRAIN_METHODS, "local", "raw")
"""All five compared methods: three pretrained encoders, local end-to-end, raw states."""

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
) -> Any:
    """A config field: its default, a one-line meaning, where the default comes from, its range.

    ``paper``: the value the paper states or fixes by naming an algorithm (TD3 "as written", eq 4 as written,
    raw states), given wherever it differs from our default or is not the default's source; a
    ``source="paper"`` field's default is the paper's value. Left out: the paper leaves the key open.
    ``effect``: what changing the key does to a run's results. ``result`` = changes them; ``rounding`` = equal
    to float rounding only (device, threads, compiled step); ``execution`` = bit-identical (how a run is spread
    over processes and machines, timeouts, when it checkpoints; ``EXECUTION_IF`` lists the few that are only under a
    condition); ``report`` = only what the report shows. ``fdrl.pipeline.prepare_run_dir`` lets every key but a
    ``result`` one change between invocations of one run directory.
    """
    if effect not in EFFECTS:
        raise ValueError(f"effect {effect!r} is not one of {EFFECTS}")
    if source not in SOURCES:
        raise ValueError(f"source {source!r} is not one of {SOURCES}")
    if source == "paper" and paper is NOT_IN_PAPER:
        paper = default
    meta = {"help": help, "source": source, "min": min, "max": max, "choices": choices, "paper": paper,
            "effect": effect}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class RunSection:
    """What to run: tasks, methods, seeds, device."""

    tasks: list[str] = param(list(TASKS), "MetaWorld v3 tasks, one federated client each (section 4.1: N = 7, the "
                             "paper7 set); names of any of the 50 v3 tasks and sets paper7, mt10, mt50 (MetaWorld's "
                             "own MT10/MT50 lists), expanded in order when the config loads",
                             source="paper")
    methods: list[str] = param(list(METHODS), "methods compared downstream: ours and the four baselines of "
                               "section 4.2", source="paper")
    seed: int = param(0, "master seed: datasets, pretraining and the first RL seed derive from it", min=0)
    device: str = param("auto", "torch device for training: auto (cuda if available), cpu or cuda",
                        choices=("auto", "cpu", "cuda"), effect="rounding")
    episode_steps: int = param(500, "steps per episode in collection, RL and evaluation (section 4.1: \"capped at "
                               "500 environment steps\"; MetaWorld truncates at 500)", source="paper", min=1, max=500)
    torch_threads: int = param(
        1, "torch intra-op threads (0 = all cores); 1 because our small batched matmuls gain little from more "
        "and OpenMP threads waiting for a busy core slow every step on a shared machine; parallelism comes from "
        "federation.embedded_workers and batched agents instead (docs/experiments/settings.md)", min=0,
        effect="rounding")
    executor: str = param(
        "local", "where the pretrain and train stages run: local = this machine (rl.parallel_methods worker "
        "processes); ray = one Ray task per method's pretraining and per method's training, on the cluster at "
        "run.address (fdrl.ray_executor; needs the ray extra); results are identical for either (docs/scaling.md)",
        choices=("local", "ray"), effect="execution")
    address: str = param(
        "", "the Ray cluster of run.executor = ray: empty = a local Ray started for this invocation (one CPU per "
        "usable core); auto = the cluster `ray start` runs on this machine; HOST:PORT = its head node's GCS address "
        "(`ray start --head` prints it). Every node must see the run directory at the same path (a shared "
        "filesystem) unless run.storage is set", effect="execution")
    storage: str = param(
        "", "where the Ray tasks of run.executor = ray find and keep the run's files: empty = the run directory "
        "itself (every node mounts it at the same path); else a pyarrow filesystem URI (s3://bucket/prefix, "
        "gs://bucket/prefix, hdfs://host/path, file:///abs/path): the driver uploads the run directory there, each "
        "task works in a node-local scratch copy and uploads every file as soon as it is written, and the driver "
        "downloads each finished stage's files back (fdrl.storage, docs/scaling.md); unused by run.executor = local",
        effect="execution")
    task_retries: int = param(
        3, "times a Ray task whose worker process or node died is started again (it resumes from the stage's last "
        "checkpoint: rl.checkpoint_every steps, every pretraining round); errors raised by the stage are not "
        "retried", min=0, effect="execution")


@dataclass
class CollectSection:
    """Offline trajectories per client (section 3.4.1: a mixture of random and expert data)."""

    random_episodes: int = param(10, "uniform-random-action episodes per client (state-action coverage)", min=0)
    expert_episodes: int = param(10, "noisy scripted-expert episodes per client (metaworld.policies)", min=0)
    expert_action_noise: float = param(
        0.3, "std of Gaussian noise added to the expert's actions (clipped to [-1, 1]) for coverage; "
        "0.3 keeps the expert's success high while visiting off-path states", min=0.0)
    validation_fraction: float = param(
        0.2, "fraction of each client's episodes (whole episodes) held out for validation and fingerprints",
        min=0.0, max=0.9)


@dataclass
class RepresentationSection:
    """Local representation learning (section 3.4.1, 4.1): E_theta, F_phi and their losses (eq 1-8)."""

    latent_dim: int = param(16, "dimension D of z(s) and z(s,a)", source="paper", min=1)
    encoder_hidden: list[int] = param([64, 64], "hidden layers of the state encoder E_theta (ReLU)", source="paper")
    dynamics_hidden: list[int] = param([64, 64], "hidden layers of the action-conditioned module F_phi (section "
                                       "4.1 gives the sizes, not the activation: ReLU as E_theta's)", source="paper")
    dynamics_form: str = param("paper", "F_phi output: paper = MLP([z, a]) (section 4.1); residual = z + MLP([z, a]) "
                               "(use with weight_wrong_action 0.1); how each compares with the trivial z(s') ~ z(s): "
                               "docs/experiments/validity-2026-12-15.md", source="paper",
                               choices=("paper", "residual"))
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
        "independent", "how (t1, t2) pairs of eq 2-4 are drawn (the paper does not say): independent = a second "
        "sampled batch (Botteghi et al. 2021, the continuous-action priors the paper cites as [22]); permutation = "
        "a within-batch permutation", source="literature", choices=("independent", "permutation"))
    causality_variant: str = param(
        "paper", "eq 4 as written, over every pair (paper), or only over pairs with different rewards "
        "(reward_masked, Jonschkowski & Brock 2015)", source="paper", choices=("paper", "reward_masked"))
    final_dynamics_epochs: int = param(
        20, "after the last round, epochs of eq 6-8 fitting each client's F_phi to its frozen exported encoder "
        "E_theta^(R), because F_phi trained against the pre-aggregation local encoder and never met the exported "
        "one; 0 = export the pair as trained (what 20 and 50 gave: docs/experiments/validity-2026-12-15.md)", min=0,
        paper=0)
    weight_dynamics: float = param(1.0, "w_dyn in eq 8", min=0.0)
    weight_wrong_action: float = param(1.0, "w_wa in eq 8; 0.1 with dynamics_form = residual, where at T 0.1 a "
                                       "weight of 1 outweighs eq 6 (docs/experiments/settings.md)", min=0.0)
    contrastive_temperature: float = param(0.1, "temperature T of the wrong-action loss (eq 7)", min=1e-8)
    contrastive_eps: float = param(1e-6, "epsilon inside the log of eq 7 for numerical stability", min=0.0)
    wrong_action_cosine: str = param(
        "absolute", "vectors whose cosines eq 7 compares: absolute = z_hat(s, a) and z(s') (eq 7 as written); "
        "displacement = each minus z(s), the predicted change against the actual one, which does not vanish when a "
        "step moves z by a small fraction of its norm (fdrl.representation.dynamics)", source="paper",
        choices=("absolute", "displacement"))
    observation_std_floor: float = param(
        0.0, "if > 0, standardise observations per client with std floored at this value; 0 = raw "
        "observations as in the paper (section 4.1: E_theta maps \"the raw state\"; a floor avoids amplifying "
        "near-constant dims)", source="paper", min=0.0)
    fingerprint_batches: int = param(50, "validation batches averaged into summary e_i (section 4.1)", source="paper",
                                     min=1)
    fingerprint_batch_size: int = param(64, "size of each fingerprint batch", source="paper", min=1)
    compile: str = param(
        "auto", "training step: off = eager (bit-identical across stacks and engines); on = the whole step under "
        "torch.compile (needs a C++ compiler and a compile before the first step; equal to eager only to float "
        "rounding, still deterministic per seed; faster per step at the paper's size, docs/experiments/settings.md); "
        "auto = on for embedded runs of >= compile_min_steps steps per stack "
        "(the paper's sizes: yes; smoke and demo: no) where a C++ compiler exists",
        choices=("off", "on", "auto"), effect="rounding")
    compile_min_steps: int = param(20_000, "optimiser steps per stack from which compile = auto compiles (enough "
                                   "steps for the per-step saving to repay the compile)", min=1, effect="rounding")


@dataclass
class FederationSection:
    """Federated aggregation (section 3.4.2, eq 9-14) and the engines that run it."""

    rounds: int = param(100, "federated rounds R", source="paper", min=1)
    similarity_temperature: float = param(
        1.0, "T of eq 12's softmax over the similarity scores; with similarity_normalisation = zscore it counts in "
        "units of the round's std of sim_i (1: a client one std above the mean gets e times the weight of an average "
        "one); with none it is eq 12's T on raw cosines, which lie close to 1, so only a small T (configs/paper.toml: "
        "0.01) keeps the weights selective; the paper gives no value (the choice: "
        "docs/experiments/validity-2026-12-15.md)", min=1e-8)
    uniform_mix: float = param(0.5, "alpha of eq 12: weight of the similarity softmax vs the uniform prior 1/N",
                               min=0.0, max=1.0)
    global_mix: float = param(1.0, "alpha of eq 14: 1 = overwrite local theta by the global one (FedAvg), "
                              "0 = keep local", min=0.0, max=1.0)
    share_dynamics: bool = param(False, "also aggregate F_phi; the paper aggregates theta of the state encoder "
                                 "z(s; theta_i) (Algorithm 1, lines 4 and 10; FedAvg in section 4.2: \"client state "
                                 "encoder parameters are aggregated\")", source="paper")
    similarity_normalisation: str = param(
        "zscore", "scores fed to eq 12's softmax: none = sim_i as written (eq 12 exactly); zscore = sim_i "
        "standardised over the round's clients, (sim_i - mean) / std, so T counts in units of that round's spread "
        "and one T serves any spread of the cosines (docs/experiments/validity-2026-12-15.md)",
        choices=("none", "zscore"), paper="none")
    pretrain_per_seed: bool = param(
        True, "RL seed k of fdrl/fedavg/centralized uses representations pretrained with seed k (all seeds in one "
        "batched job), so a seed's std covers the whole pipeline as local's does; false = one pretraining for all "
        "RL seeds (the cheaper reading of the paper)")
    engine: str = param("embedded", "embedded (in-process, fast) or flower (Flower simulation engine)",
                        choices=("embedded", "flower"), effect="execution")
    client_timeout_s: float = param(600.0, "seconds the server waits for a client's reply in a round (a fault "
                                    "limit, not a setting of the experiment: rounds whose clients reply in time are "
                                    "bit-identical for any value; a client past it is left out of that round and its "
                                    "round log says so)", min=1.0, effect="execution")
    update_norm_bound: float = param(0.0, "if > 0, reject a client update whose L2 distance from the last "
                                     "global encoder exceeds this bound; 0 = no bound (the paper has none)", min=0.0,
                                     paper=0.0)
    embedded_workers: int = param(
        0, "processes the embedded engine splits the clients over (one batched stack and one torch thread each; "
        "results are bit-identical for any value); 0 = auto: one per usable CPU core, at most one per client, for "
        "CPU runs of >= auto_workers_min_steps planned steps per stack, else 1 (on a machine busy with other work "
        "set 1: the workers would wait for cores; docs/experiments/settings.md)", min=0, effect="execution")
    auto_workers_min_steps: int = param(5_000, "planned optimiser steps per stack from which embedded_workers = 0 "
                                        "starts worker processes (below it a worker's start costs more than it "
                                        "saves)", min=1,
                                        effect="execution")
    client_cpus: int = param(1, "CPUs per virtual client in the Flower simulation engine (Ray); more than the "
                             "machine has hangs Ray, so it is capped at the machine's count", min=1, effect="execution")
    client_gpus: float = param(
        0.0, "GPU share per virtual client in the Flower simulation engine where the clients train on cuda "
        "(run.device = cuda, or auto on a machine with a GPU; ignored on the CPU); 0 = auto: 1 / ceil(clients / GPUs) "
        "rounded down to Ray's 0.0001, so that all clients of a round fit on the machine's GPUs at once (7 clients on "
        "one GPU: 0.1428 each)", min=0.0, max=1.0, effect="execution")


@dataclass
class RLSection:
    """Downstream TD3 with frozen embeddings (section 3.5, 4.1, Algorithm 2)."""

    tasks: list[str] = param([], "tasks that train TD3 downstream, each one of run.tasks (task or set names, "
                             "as run.tasks; every client still "
                             "pretrains); empty = all of run.tasks (the paper trains every client's task, section 4.3)",
                             paper=[])
    total_steps: int = param(200_000, "environment steps per (method, task, seed) (section 4.1)", source="paper", min=1)
    seeds: int = param(3, "independent RL seeds per (method, task) (section 4.1: \"three independent random seeds\")",
                       source="paper", min=1)
    hidden: list[int] = param([256, 256], "hidden layers of the actor (section 4.1: two of 256) and of each critic "
                              "(\"following the TD3 formulation\": 2x256 as in Fujimoto's reference implementation "
                              "sfujim/TD3; the 2018 paper had 400-300)", source="paper")
    gamma: float = param(0.99, "discount factor", source="paper", min=0.0, max=1.0)
    tau: float = param(0.005, "Polyak coefficient of the target networks", source="paper", min=0.0, max=1.0)
    policy_delay: int = param(2, "critic updates per actor and target update", source="paper", min=1)
    batch_size: int = param(256, "TD3 minibatch size", source="paper", min=1)
    exploration_noise: float = param(0.2, "std of Gaussian exploration noise on actions", source="paper", min=0.0)
    target_noise: float = param(0.2, "std of target policy smoothing noise (Fujimoto et al. 2018)",
                                source="literature", min=0.0)
    target_noise_clip: float = param(0.5, "clip of the target smoothing noise (Fujimoto et al. 2018)",
                                     source="literature", min=0.0)
    learning_rate: float = param(3e-4, "Adam learning rate of actor and critics (Fujimoto's reference "
                                 "implementation sfujim/TD3, with 2x256 networks and batch 256; the 2018 paper used "
                                 "1e-3)", source="literature", min=0.0)
    actor_preactivation_penalty: float = param(
        0.1, "lambda of lambda * mean(u^2) added to the actor loss, u = the actor's pre-tanh output (0 = TD3 as "
        "written); keeps the actor's tanh from saturating, where that action dimension stops learning (docs/rl.md; "
        "learning checks: docs/experiments/rl-learning-checks.md)", min=0.0,
        paper=0.0)
    learning_starts: int = param(5_000, "uniform-random warm-up steps before the policy acts and updates", min=0)
    buffer_size: int = param(1_000_000, "replay buffer capacity (Fujimoto et al. 2018)", source="literature", min=1)
    parallel_methods: int = param(
        0, "methods whose train stages run at once (`fdrl train`, `fdrl run`), one worker process each; 0 = auto: "
        "one per usable CPU core, at most one per method, on the CPU (1 on a GPU); results are identical for any "
        "value (each method is its own trainer)", min=0, effect="execution")
    env_workers: int = param(
        0, "processes that step the agents' training and evaluation environments (shared-memory actions and "
        "observations, fdrl.rl.vecenv); 1 = in the trainer's own process; 0 = auto: 1 on the CPU, where "
        "rl.parallel_methods already gives each core a trainer (docs/scaling.md), one per usable core but the "
        "trainer's on a GPU; results are identical for any value",
        min=0, effect="execution")
    overlap_env_update: bool = param(
        True, "on the updates that leave the actor unchanged (policy_delay - 1 of every policy_delay), act and "
        "start the next environment step before computing the update, so that env workers (or, on a GPU, this "
        "process) step MuJoCo while the update runs; every random draw keeps its order and the stored "
        "transitions and results are identical to off (docs/scaling.md)", effect="execution")
    reward_scale: float = param(
        1.0, "multiplier on rewards stored in the replay buffer (1 = TD3 as written; Adam's steps do not scale "
        "with the reward, so a smaller scale changes little: docs/experiments/rl-learning-checks.md)", min=0.0,
        paper=1.0)
    eval_every: int = param(5_000, "steps between evaluations: the paper does not state it; Table 2's AUC Std = "
                            "28.0 x Mean Seed Std in every row means 28 checkpoints = 70% of 40, i.e. one every "
                            "5,000 of 200,000 steps", source="inferred", min=1)
    eval_episodes: int = param(10, "episodes of the deterministic policy per evaluation", min=1)
    checkpoint_every: int = param(20_000, "steps between checkpoints of agents, optimisers, buffers and RNGs", min=1,
                                  effect="execution")
    precision: str = param("fp32", "matmul precision of TD3 updates: fp32 or bf16 (autocast, weights cast once per "
                           "step; acting and evaluation stay fp32); bf16 is cheaper per update on CPUs with bf16 "
                           "units and not yet shown to learn as fp32 does (docs/experiments/rl-throughput.md, "
                           "rl-learning-checks.md)",
                           choices=("fp32", "bf16"))
    update_graph: str = param(
        "off", "how the TD3 update runs (fdrl.rl.graph): off = the networks' modules, eagerly; compile = the update as "
        "one function of fixed tensors (static shapes, Adam and Polyak inside) under torch.compile (inductor; on a GPU "
        "mode reduce-overhead, i.e. with CUDA graphs; needs a C++ compiler on the CPU, where compiling takes "
        "minutes, docs/scaling.md); "
        "cudagraph = that function's eager kernels recorded once into CUDA graphs and replayed (GPU only); compile "
        "equals off to float rounding (tests/test_update_graph.py), the function run eagerly equals off bit for bit; "
        "local stays eager (its encoder trains on offline rows)", choices=("off", "compile", "cudagraph"),
        effect="rounding")
    device_sampling: bool = param(
        False, "draw each agent's minibatch indices and target smoothing noise on the device, as a counter-based "
        "function of its seed and update number (fdrl.rl.sampling: no generator state, no host-to-device copy, inside "
        "the update's graph), instead of from its numpy generator; the same distributions, other numbers: changes "
        "results (warm-up actions, exploration noise and local's offline rows stay on the host generator)")
    terminate_on_success: bool = param(False, "end a training episode at its first success and treat it as "
                                       "terminal in the TD target (MetaWorld's optional termination; the paper's "
                                       "episodes are \"capped at 500 environment steps\", section 4.1)", paper=False)
    replay_offline: bool = param(
        False, "write each agent's task's offline training split (the `fdrl collect` dataset its encoders pretrained "
        "on: random and noisy-expert episodes) into its replay buffer before the first step, rewards scaled by "
        "rl.reward_scale like every row, for every method alike (raw too: the data is the client's own); the paper's "
        "buffer starts empty (Algorithm 2); a protocol change for tasks whose exploration never reaches success, "
        "e.g. drawer-open (docs/experiments/drawer-open-2026-12-15.md)", paper=False)
    standardise_embeddings: bool = param(
        False, "pretrained methods only: rescale each agent's frozen z(s) and z(s, a) to mean 0 and std 1 per "
        "dimension over its task's offline training split (the `fdrl collect` rows, read with the frozen encoder once "
        "before the first step and folded into E_theta's and F_phi's weights), so TD3's extra inputs are on the "
        "state's scale; off = the embeddings as the encoder outputs them (Algorithm 2), which sit far from the origin "
        "(docs/experiments/embedding-scale-2026-12-21.md); needs F_phi's paper form (representation.dynamics_form)",
        paper=False)
    local_replay_fraction: float = param(
        0.0, "local baseline only: fraction of its representation minibatch (representation.batch_size rows for eq "
        "1-8) drawn from the agent's replay buffer instead of its task's offline dataset; 0 = every row offline, as "
        "section 4.2's 'all baselines use the same offline datasets' (the pretrained encoders saw only those rows); "
        "> 0 also fits the encoder to the states the agent's own policy visits", min=0.0, max=1.0)


@dataclass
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
    bootstrap_samples: int = param(2000, "bootstrap resamples for report.ci_method=bootstrap, for the intervals of "
                                   "F-DRL's change against FedAvg (Table 2) and for rliable's stratified-bootstrap IQM "
                                   "intervals (rliable defaults to 50000; fewer keeps the report fast)", min=100,
                                   effect="report")


@dataclass
class Config:
    """The whole configuration of one run."""

    run: RunSection = field(default_factory=RunSection)
    collect: CollectSection = field(default_factory=CollectSection)
    representation: RepresentationSection = field(default_factory=RepresentationSection)
    federation: FederationSection = field(default_factory=FederationSection)
    rl: RLSection = field(default_factory=RLSection)
    report: ReportSection = field(default_factory=ReportSection)


def check_method(method: str, allowed: tuple[str, ...] = METHODS, stage: str = "training") -> str:
    """``method`` if ``stage`` knows it (``allowed``), else a one-line ``ConfigError`` naming the nearest valid one."""
    if method not in allowed:
        nearest = difflib.get_close_matches(method, allowed, n=1)
        hint = f" (did you mean {nearest[0]}?)" if nearest else ""
        raise ConfigError(f"method {method!r} has no {stage} stage{hint}; choose one of {', '.join(allowed)}")
    return method


def downstream_tasks(config: Config) -> list[str]:
    """The tasks that train TD3 (``rl.tasks``, in ``run.tasks`` order; empty = every client)."""
    return [t for t in config.run.tasks if t in config.rl.tasks] if config.rl.tasks else list(config.run.tasks)


# ----------------------------------------------------------------------------- deviations from the paper


@dataclass(frozen=True)
class Setting:
    """One config key in force, beside the paper's value for it (``NOT_IN_PAPER`` where it has none)."""

    key: str
    value: Any
    paper: Any
    source: str
    effect: str
    help: str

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
    for section, cls in _sections().items():
        body = getattr(config, section)
        for f in dataclasses.fields(cls):
            key, meta = f"{section}.{f.name}", f.metadata
            out.append(Setting(key, _effective(config, key, getattr(body, f.name)), meta["paper"], meta["source"],
                               meta["effect"], meta["help"]))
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


# ----------------------------------------------------------------------------- validation


def _sections() -> dict[str, type]:
    return {f.name: f.type if isinstance(f.type, type) else _resolve(f.type) for f in dataclasses.fields(Config)}


def _resolve(name: str) -> type:
    return globals()[name]


def _field_types(section_cls: type) -> dict[str, Any]:
    return typing.get_type_hints(section_cls)


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    origin = typing.get_origin(annotation)
    if origin is list:
        (item_type,) = typing.get_args(annotation)
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {key} must be a list of {item_type.__name__}, got {value!r}; "
                              f"write e.g. {key}=a,b")
        return [_coerce(v, item_type, key) for v in value]
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"internal: union type for {key}")
    if annotation is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"config key {key} must be true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, bool):
            raise ConfigError(f"config key {key} must be an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.replace("_", ""))
            except ValueError:
                pass
        raise ConfigError(f"config key {key} must be an integer, got {value!r}")
    if annotation is float:
        if isinstance(value, bool):
            raise ConfigError(f"config key {key} must be a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"config key {key} must be a number, got {value!r}")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key {key} must be a string, got {value!r}")
    raise ConfigError(f"internal: unsupported type {annotation} for {key}")


def _check_range(value: Any, meta: dict[str, Any], key: str) -> None:
    values = value if isinstance(value, list) else [value]
    for v in values:
        if meta["choices"] is not None and v not in meta["choices"]:
            nearest = difflib.get_close_matches(str(v), [str(c) for c in meta["choices"]], n=1)
            hint = f" (did you mean {nearest[0]}?)" if nearest else ""
            raise ConfigError(f"config key {key} = {v!r} is not one of {', '.join(map(str, meta['choices']))}{hint}")
        if meta["min"] is not None and v < meta["min"]:
            raise ConfigError(f"config key {key} = {v!r} is below its minimum {meta['min']}")
        if meta["max"] is not None and v > meta["max"]:
            raise ConfigError(f"config key {key} = {v!r} is above its maximum {meta['max']}")


def valid_keys() -> list[str]:
    """Every ``section.key`` a config accepts."""
    keys = []
    for section, cls in _sections().items():
        keys += [f"{section}.{f.name}" for f in dataclasses.fields(cls)]
    return keys


def _unknown_key(key: str) -> ConfigError:
    nearest = difflib.get_close_matches(key, valid_keys(), n=1, cutoff=0.5)
    hint = f"; did you mean {nearest[0]}?" if nearest else "; see docs/hyperparameters.md for valid keys"
    return ConfigError(f"unknown config key {key}{hint}")


def set_value(config: Config, key: str, value: Any) -> None:
    """Set ``section.key`` to ``value`` (coerced to the field's type and range-checked)."""
    section_name, _, name = key.partition(".")
    sections = _sections()
    if section_name not in sections or not name:
        raise _unknown_key(key)
    section = getattr(config, section_name)
    fields = {f.name: f for f in dataclasses.fields(section)}
    if name not in fields:
        raise _unknown_key(key)
    coerced = _coerce(value, _field_types(type(section))[name], key)
    _check_range(coerced, dict(fields[name].metadata), key)
    setattr(section, name, coerced)


def _apply_mapping(config: Config, mapping: dict[str, Any], origin: str) -> None:
    for section_name, body in mapping.items():
        if not isinstance(body, dict):
            raise ConfigError(f"{origin}: top-level key {section_name} must be a [section] table; "
                              f"valid sections: {', '.join(_sections())}")
        for name, value in body.items():
            set_value(config, f"{section_name}.{name}", value)


def _check_consistency(config: Config) -> None:
    config.run.tasks = resolve_tasks(config.run.tasks, "run.tasks")  # set names -> their tasks; names checked
    config.rl.tasks = resolve_tasks(config.rl.tasks, "rl.tasks")
    if not config.run.tasks:
        raise ConfigError(f"run.tasks is empty; choose a set ({', '.join(TASK_SETS)}) or MetaWorld v3 task names")
    for method in config.run.methods:
        if method not in METHODS:
            nearest = difflib.get_close_matches(method, METHODS, n=1)
            hint = f" (did you mean {nearest[0]}?)" if nearest else ""
            raise ConfigError(f"unknown method {method!r}{hint}; valid methods: {', '.join(METHODS)}")
    for task in config.rl.tasks:
        if task not in config.run.tasks:
            raise ConfigError(f"rl.tasks lists {task!r}, which is not a client (run.tasks: "
                              f"{', '.join(config.run.tasks)}); every downstream task must be a client")
    if config.collect.random_episodes + config.collect.expert_episodes < 2:
        raise ConfigError("collect.random_episodes + collect.expert_episodes must be at least 2 "
                          "(one training and one validation episode)")


def available_presets() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def load_config(
    preset: str | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    file: Path | None = None,
    text: str | None = None,
) -> Config:
    """Defaults, then a preset (``configs/<preset>.toml``), a config file or config ``text`` (TOML, e.g. what
    ``to_toml`` wrote and a Flower message carries), then ``key=value`` overrides."""
    if sum(x is not None for x in (preset, file, text)) > 1:
        raise ValueError("load_config takes one of preset, file and text")
    config = Config()
    if preset is not None:
        path = CONFIG_DIR / f"{preset}.toml"
        if not path.is_file():
            presets = available_presets()
            nearest = difflib.get_close_matches(preset, presets, n=1)
            hint = f" (did you mean {nearest[0]}?)" if nearest else ""
            raise ConfigError(f"unknown preset {preset!r}{hint}; valid presets: {', '.join(presets)}")
        file = path
    if file is not None:
        _apply_mapping(config, read_toml(file), str(file))
    if text is not None:
        _apply_mapping(config, parse_toml(text, "the config text"), "the config text")
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} is not key=value; write e.g. --set rl.total_steps=50000")
        set_value(config, key.strip(), _parse_scalar(value.strip()))
    _check_consistency(config)
    return config


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning a syntax error into a one-line ``ConfigError``."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML ({exc}); fix the syntax") from None


def parse_toml(text: str, origin: str) -> dict[str, Any]:
    """``tomllib.loads`` with a syntax error as a one-line ``ConfigError`` naming ``origin``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin} is not valid TOML ({exc}); fix the syntax") from None


def _parse_scalar(text: str) -> Any:
    """Parse a command-line value as TOML when it is a TOML literal, else keep it as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def to_dict(config: Config) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(config)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(value)


def to_toml(config: Config) -> str:
    """The resolved config as TOML text (what ``config.toml`` in the run directory holds)."""
    lines = []
    for section, body in to_dict(config).items():
        lines.append(f"[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in body.items()]
        lines.append("")
    return "\n".join(lines)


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
    section_name, _, name = key.partition(".")
    fields = {f.name: f for f in dataclasses.fields(_sections()[section_name])}
    effect = fields[name].metadata["effect"]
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
    out = [
        "# Hyperparameters",
        "",
        "Generated from `src/fdrl/config.py` by `python -m fdrl.config > docs/hyperparameters.md`;",
        "a test keeps the two in sync. Source: **paper** = a value the F-DRL paper states; **inferred** = a",
        "value the paper implies without stating it (the reasoning is in the meaning column); **literature** =",
        "from the cited work; **ours** = the paper leaves it open, the reason is in the meaning column.",
        "Paper: the paper's value where it differs from our default or is not its source (`=` = the default;",
        "empty = the paper leaves the key open). Effect: what changing the key does to a run: **result** =",
        "changes results; **rounding** = float rounding only; **execution** = bit-identical; **report** = only",
        "what the report shows (the last three are never deviations of the method).",
        "`fdrl run` prints the deviations of its config from the paper and the report lists them;",
        "`--preset paper` (`configs/paper.toml`) is the paper as written.",
        "Override any key with `--set section.key=value`; presets in `configs/` change some of them.",
        "",
        "Effect: what changing the key does to a run, and so whether it may change between invocations of one",
        "run directory (`fdrl run --out R --set KEY=VALUE` on an existing `R`). **result** = changes the results:",
        "refused (`ConfigError` naming the key, old -> new; rerun with the same options or choose a new `--out`).",
        "**rounding** = results equal only to float rounding (device, threads, compiled step): accepted with a",
        "one-line warning. **execution** = bit-identical results (how the run is spread over processes and",
        "machines, timeouts, checkpoint cadence) and **report** = only what the report shows: accepted silently.",
        "A few execution keys are bit-identical only under a condition (said in the column), else rounding:",
        "the federation ones group clients into stacks and `representation.compile = auto` decides per stack",
        "whether to compile; with `run.torch_threads = 0` method workers run one thread, the main process all.",
        "An accepted change updates the run's `config.toml` (the report shows what ran last) and is recorded",
        "in `stages/invocations.json`.",
        "",
    ]
    for section, cls in _sections().items():
        out += [f"## `{section}`", "", (cls.__doc__ or "").strip(), "",
                "| key | default | source | paper | effect | meaning |", "|---|---|---|---|---|---|"]
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            meta = f.metadata
            paper = ("" if meta["paper"] is NOT_IN_PAPER else "=" if meta["paper"] == default and
                     meta["source"] == "paper" else f"`{_toml_value(meta['paper'])}`")
            meaning = meta["help"].replace("|", "\\|")
            key = f"{section}.{f.name}"
            effect = meta["effect"]
            if key in EXECUTION_IF:
                effect += f" if {EXECUTION_IF[key][1]}, else rounding"
            out.append(f"| `{key}` | `{_toml_value(default)}` | {meta['source']} | {paper} | {effect} | {meaning} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    import sys

    sys.stdout.write(hyperparameters_markdown())
