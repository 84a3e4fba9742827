"""The experiment plan: budgets and variants (what is trained, what is evaluated, with which settings).

A variant's ``config`` is everything that determines its result; its hash (chained with the hashes of the
variants it depends on) names its work folder and is stored in its result JSON, so a finished variant is
skipped only while nothing it depends on has changed.

CM2 runs go through the trainer's own entry point, ``python -m habitat_baselines.run --config-name=<cfg>``,
with the overrides listed in each variant (see :mod:`experiments.cm2_runs`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from experiments.instruction_controls import KINDS as CONTROL_KINDS
from experiments.instruction_controls import ROW_LABELS as CONTROL_LABELS
from habitat_extensions.conventions import MAX_EPISODE_STEPS
from habitat_extensions.embedded.datasets.generate import GenerationParams

SPLITS: tuple[str, ...] = ("val_seen", "val_unseen")


@dataclass(frozen=True)
class Budget:
    """Sizes of one budget. Samples = updates x batch size."""

    name: str
    dataset: GenerationParams
    data_root: str  # relative to the repository (the generator's --out)
    eval_episodes_per_split: int  # CM2 evaluation subset (spread over scenes; baselines report it too)
    seg_frames: int
    seg_updates: int
    train_episodes: int  # train episodes collected for CM2 / CM2-GT (-1: all)
    cm2_updates: int
    cm2_gt_updates: int  # CM2-GT and its variants (384, appendix ablations): compared at equal samples
    # The data-scaling run: CM2-GT again on more train episodes and more updates, to see whether what the budget
    # lacks (no STOP, a blurred goal heatmap) is a matter of data.
    scaled_train_episodes: int
    cm2_gt_scaled_updates: int
    batch_size: int
    # Subset episodes whose samples give Table 3's IoU / F1 / PCW (and the appendix PCW).
    map_eval_episodes: int
    map_eval_samples: int  # evenly spaced samples of those (-1: all)
    num_environments: int
    max_episode_steps: int = 500  # the paper's (and VLN-CE's) step budget
    # RGB frames are downsampled by this for the segmenter (pretraining, collection and evaluation alike).
    segmenter_downsample: int = 1
    qualitative_episodes: int = 1
    checkpoints: int = 2  # checkpoints per training (the last is evaluated)
    # cm2.model.preset of every CM2 model (docs/fidelity.md): the CPU budgets train the small network.
    model_preset: str = "cpu_small"
    # Train episodes collected (with cameras and the segmenter) for CM2's store; None: train_episodes.
    cm2_train_episodes: Optional[int] = None
    # Whether a store of fewer than all train episodes spreads them over the houses (cm2.data.spread_over_scenes)
    # instead of taking the first ids, which come from a few houses (large: 2,000 of 26 of the 152 houses).
    spread_store_episodes: bool = False
    # CM2-GT's samples: from a collected store (the budgets before ground-truth sampling, whose cached results
    # were trained that way) or made from the houses' ground truth while training (cm2.data.source, no store).
    gt_samples_from_store: bool = True
    # cm2.model.projection of CM2's store and models (docs/fidelity.md, "projection rule"); None: the config's
    # (the authors' rule for the faithful preset, the plugin's for cpu_small).
    cm2_projection: Optional[str] = None
    # CM2 and CM2-w/o-MapAttn start from the trained CM2-GT's weights where names and shapes match (text layer,
    # map encoder, path attention, waypoint UNet: cm2.train.init_from), so their samples go to the map predictor
    # and to the path predictor's adaptation to predicted maps (docs/fidelity.md, "CM2's schedule").
    cm2_warm_start: bool = False
    # What a plain ``--budget <name>`` runs (None: every variant); the rest still runs with ``--only``.
    default_variants: Optional[tuple[str, ...]] = None
    notes: str = ""

    def to_dict(self) -> dict[str, Any]:
        skip = ("notes", "default_variants")
        # Absent from older results (their hashes stay as they were).
        defaults = {
            "cm2_train_episodes": None,
            "gt_samples_from_store": True,
            "spread_store_episodes": False,
            "cm2_projection": None,
            "cm2_warm_start": False,
        }
        d = {
            k: v
            for k, v in self.__dict__.items()
            if k not in skip and not (k in defaults and v == defaults[k])
        }
        d["dataset"] = self.dataset.to_dict()
        return d


# Every default run starts with the baselines and the evaluation subset the CM2 rows are measured on.
BASELINES_AND_SUBSET: tuple[str, ...] = (
    "random",
    "handcrafted",
    "oracle_shortest",
    "oracle_reference",
    "eval_subset",
)

# The small budget's default run: Table 1 (baselines, CM2, CM2-GT, no-language), Table 3, Table 4's tau rows.
SMALL_DEFAULT: tuple[str, ...] = (
    *BASELINES_AND_SUBSET,
    "cm2_gt",
    "cm2_gt_tau1.0",
    "cm2_gt_tau1.5",
    "cm2",
    "cm2_no_language",
    "map_cm2",
    "map_cm2_no_map_attn",
    "qualitative",
)

# The medium budget's default run: CM2-GT trained on 16K samples with its no-language control and tau rows, and
# CM2 on 12K samples with its no-language control, Table 3 (CM2 vs CM2-w/o-MapAttn, the second CM2 training), the
# appendix's path-prediction ablations (three more CM2-GT trainings), CM2-GT-384 and the data-scaling run, against
# the baselines on a 10-episode subset per split (~5 h of 2 CPU cores, bf16 training).
MEDIUM_DEFAULT: tuple[str, ...] = (
    *BASELINES_AND_SUBSET,
    "cm2_gt",
    "cm2_gt_no_language",
    "cm2_gt_tau1.0",
    "cm2_gt_tau1.5",
    "cm2_gt_gamma0",
    "cm2",
    "cm2_no_language",
    "map_cm2",
    "map_cm2_no_map_attn",
    "cm2_gt_no_p0",
    "cm2_gt_no_xi",
    "cm2_gt_no_p0_no_xi",
    "map_cm2_gt",
    "map_cm2_gt_no_p0",
    "map_cm2_gt_no_xi",
    "map_cm2_gt_no_p0_no_xi",
    "cm2_gt_384",
    "qualitative",
    # The data-scaling run.
    "cm2_gt_scaled",
    "cm2_gt_scaled_no_language",
    "cm2_gt_scaled_tau1.0",
    "cm2_gt_scaled_tau1.5",
    "map_cm2_gt_unseen",
    "map_cm2_gt_scaled",
    "map_cm2_gt_scaled_unseen",
)

# The large budget's default run: CM2-GT (300K samples) and CM2 / CM2-w/o-MapAttn (32K each, warm-started), CM2's and
# CM2-GT's no-language controls and tau rows, Table 3, against the baselines, every row on the whole val_seen (198)
# and val_unseen (360) splits at the protocol's 500 steps.
LARGE_DEFAULT: tuple[str, ...] = (
    *BASELINES_AND_SUBSET,
    "cm2_gt",
    "cm2_gt_no_language",
    "cm2_gt_tau1.0",
    "cm2_gt_tau1.5",
    "map_cm2_gt",
    "map_cm2_gt_unseen",
    "cm2",
    "cm2_no_language",
    "cm2_no_map_attn",
    "cm2_tau1.0",
    "cm2_tau1.5",
    "map_cm2",
    "map_cm2_no_map_attn",
    "qualitative",
    # The instruction controls on the whole val_unseen (experiments.instruction_controls): CM2-GT's first, CM2's
    # last, as they cost ~2.5 h each.
    *(f"cm2_gt_{kind}" for kind in CONTROL_KINDS),
    *(f"cm2_{kind}" for kind in CONTROL_KINDS),
)

BUDGETS: dict[str, Budget] = {
    # 2 shared CPU cores, well under an hour in all; CM2 training cut to a few thousand samples (see README).
    "small": Budget(
        name="small",
        dataset=GenerationParams(),  # 30 houses x 90 episodes: the generator's default
        data_root="data",
        eval_episodes_per_split=3,
        seg_frames=150,
        seg_updates=80,
        train_episodes=8,
        cm2_updates=100,
        cm2_gt_updates=100,
        scaled_train_episodes=40,
        cm2_gt_scaled_updates=400,
        batch_size=8,
        map_eval_episodes=-1,  # every episode of the evaluation subset
        map_eval_samples=40,
        num_environments=2,
        segmenter_downsample=2,  # 4x fewer pixels through the segmentation UNet at every step
        max_episode_steps=125,  # val reference paths need <= 121 steps; at 500 an undertrained agent costs ~8 min/episode
        checkpoints=2,
        default_variants=SMALL_DEFAULT,
        notes=(
            "CPU, 2 cores; a smoke-scale reproduction: 800 samples per model (paper: 500-700K), 8 train "
            "episodes collected, 3 evaluation episodes per split, episodes capped at 125 steps (paper: 500), "
            "RGB downsampled 2x for the segmenter. "
            "The CM2-GT-384 and appendix path-prediction variants are not in the default small run "
            "(`--only cm2_gt_384 cm2_gt_no_p0 cm2_gt_no_xi cm2_gt_no_p0_no_xi cm2_tau1.0 cm2_tau1.5` adds them)."
        ),
    ),
    # 2 CPU cores, about an hour: enough training for CM2-GT to act on its predictions (20x the small budget's).
    "medium": Budget(
        name="medium",
        dataset=GenerationParams(),
        data_root="data",
        eval_episodes_per_split=10,
        seg_frames=600,
        seg_updates=400,
        train_episodes=120,
        cm2_updates=1500,
        cm2_gt_updates=2000,
        scaled_train_episodes=600,  # 5x the episodes (~37K samples)
        cm2_gt_scaled_updates=8000,  # 4x the samples: 64K
        batch_size=8,
        map_eval_episodes=-1,
        map_eval_samples=80,
        num_environments=2,
        segmenter_downsample=2,
        max_episode_steps=150,
        checkpoints=2,
        default_variants=MEDIUM_DEFAULT,
        notes=(
            "CPU, 2 cores, bf16 autocast training (cm2.train.precision=auto on this AMX CPU): CM2-GT trained on "
            "16,000 samples (2,000 updates x 8; paper: ~500K) and CM2 on 12,000 (1,500 x 8; paper: ~700K), "
            "each from 120 collected train episodes; 10 evaluation episodes per split, episodes capped at 150 "
            "steps (paper: 500). CM2-GT-384 is trained like CM2-GT (16,000 samples) on 384 x 384 maps. The "
            "data-scaling run trains CM2-GT again on 600 train episodes for 64,000 samples (8,000 x 8)."
        ),
    ),
    # R2R-CE's scale on 2 CPU cores, over several sessions (every stage resumes; put --work outside the tree):
    # the default 30 houses (same val_seen / val_unseen / test files) plus 130 train-only houses = 152 train
    # houses, 13,680 train episodes. CM2-GT samples come from the ground truth while training (no store).
    "large": Budget(
        name="large",
        dataset=GenerationParams(extra_train_scenes=130),
        data_root="data/large",
        eval_episodes_per_split=-1,  # the whole splits
        seg_frames=2000,
        seg_updates=1500,
        train_episodes=-1,
        cm2_train_episodes=2000,  # ~110K camera samples collected; each 32K-sample training reads ~29 % of them
        spread_store_episodes=True,  # ~13 from each of the 152 train houses
        # x 8 = 32K samples: ~4 h of CM2 training at 2.2 samples/s (fp32, 2 cores), after the warm start from
        # CM2-GT; two carried pieces each (docs/fidelity.md, "CM2's schedule on the large budget")
        cm2_updates=4_000,
        cm2_gt_updates=37_500,  # x 8 = 300K samples
        scaled_train_episodes=-1,  # already at scale: the scaled rows are not part of this budget
        cm2_gt_scaled_updates=37_500,
        batch_size=8,
        map_eval_episodes=-1,
        map_eval_samples=400,
        num_environments=2,
        segmenter_downsample=2,
        max_episode_steps=500,
        checkpoints=6,
        gt_samples_from_store=False,
        cm2_projection="authors",  # CM2's inputs as the authors' code makes them (the store is collected once)
        cm2_warm_start=True,
        default_variants=LARGE_DEFAULT,
        notes=(
            "CPU, 2 cores, cpu_small preset, training in bf16 autocast where the CPU has it (fp32 on the AMD EPYC "
            "Zen 3 that ran it): 152 train houses / 13,680 train episodes "
            "(the default dataset's 30 houses plus 130 train-only houses; val_seen / val_unseen / test are the "
            "default dataset's files). CM2-GT trained on 300,000 samples (37,500 updates x 8; paper: ~500K) made "
            "from the ground truth at the replayed reference poses of every train episode; CM2 and "
            "CM2-w/o-MapAttn start from that CM2-GT's weights and train on 32,000 samples each (paper: ~700K "
            "from scratch) from a store of 2,000 collected train episodes. "
            "Every row on the whole val_seen (198) and val_unseen (360) splits with the 500-step budget."
        ),
    ),
    # A wiring check of every variant kind in minutes (numbers are meaningless): `--budget smoke --out /tmp/x`.
    "smoke": Budget(
        name="smoke",
        dataset=GenerationParams(),
        data_root="data",
        eval_episodes_per_split=1,
        seg_frames=16,
        seg_updates=2,
        train_episodes=2,
        cm2_updates=2,
        cm2_gt_updates=2,
        scaled_train_episodes=3,
        cm2_gt_scaled_updates=3,
        batch_size=2,
        map_eval_episodes=-1,
        map_eval_samples=8,
        num_environments=1,
        segmenter_downsample=4,
        max_episode_steps=15,
        checkpoints=1,
        notes="Wiring check only: 2 updates per model, 1 episode per split, 15-step episodes.",
    ),
    # The paper's sample counts (Sec. 4 / appendix: ~700K samples for CM2, ~500K for CM2-GT) for a GPU machine.
    # 150 houses x 90 episodes gives ~10K train episodes, R2R-CE's 10,819 train episodes in scale.
    "full": Budget(
        name="full",
        dataset=GenerationParams(scenes=150, episodes_per_scene=90),
        data_root="data/full",
        eval_episodes_per_split=-1,
        seg_frames=20_000,
        seg_updates=20_000,
        train_episodes=-1,
        cm2_updates=87_500,  # x 8 = 700K samples
        cm2_gt_updates=62_500,  # x 8 = 500K samples
        scaled_train_episodes=-1,  # the paper's scale already: the scaled run would repeat CM2-GT
        cm2_gt_scaled_updates=62_500,
        batch_size=8,
        map_eval_episodes=-1,
        map_eval_samples=-1,
        num_environments=8,
        checkpoints=10,
        model_preset="faithful",
        cm2_projection="authors",  # the store is collected under the cm2 config, whose preset is cpu_small
        notes="GPU machine; the paper's sample counts and architecture (faithful preset).",
    ),
}


@dataclass(frozen=True)
class Variant:
    """One unit of work with a cached result: ``kind`` in baseline | subset | controls_data | segmenter | store |
    train | nav_eval | map_eval | qualitative."""

    name: str
    kind: str
    config: dict[str, Any]
    depends: tuple[str, ...] = ()
    label: str = ""
    splits: tuple[str, ...] = SPLITS
    groups: tuple[str, ...] = field(default_factory=tuple)  # tables it appears in


# Models: the config name of the trainer's yaml and the overrides that make the variant.
MODEL_SPECS: dict[str, dict[str, Any]] = {
    # map_reduction is the default; it is named so these hashes differ from runs trained with a per-pixel L_m.
    "cm2": {
        "config_name": "cm2",
        "overrides": {"cm2.loss.map_reduction": "sum"},
        "updates": "cm2_updates",
        "store": "cm2",
    },
    "cm2_no_map_attn": {
        "config_name": "cm2",
        "overrides": {"cm2.model.use_map_attention": False, "cm2.loss.map_reduction": "sum"},
        "updates": "cm2_updates",
        "store": "cm2",  # the same training data as CM2 (as config/cm2_no_map_attn.yaml)
    },
    "cm2_gt": {"config_name": "cm2_gt", "overrides": {}, "updates": "cm2_gt_updates", "store": "cm2_gt"},
    "cm2_gt_384": {
        "config_name": "cm2_gt",
        "overrides": {"cm2.model.map_size": 384},
        "updates": "cm2_gt_updates",
        "store": "cm2_gt_384",
    },
    "cm2_gt_scaled": {
        "config_name": "cm2_gt",
        "overrides": {},
        "updates": "cm2_gt_scaled_updates",
        "store": "cm2_gt_scaled",
    },
    "cm2_gt_no_p0": {
        "config_name": "cm2_gt",
        "overrides": {"cm2.model.use_start_heatmap": False},
        "updates": "cm2_gt_updates",
        "store": "cm2_gt",
    },
    "cm2_gt_no_xi": {
        "config_name": "cm2_gt",
        "overrides": {"cm2.loss.lambda_traversed": 0.0},
        "updates": "cm2_gt_updates",
        "store": "cm2_gt",
    },
    "cm2_gt_no_p0_no_xi": {
        "config_name": "cm2_gt",
        "overrides": {"cm2.model.use_start_heatmap": False, "cm2.loss.lambda_traversed": 0.0},
        "updates": "cm2_gt_updates",
        "store": "cm2_gt",
    },
}
# The embedded configs' preset: not named in the overrides, so the CPU budgets' hashes stay as they were.
CONFIG_MODEL_PRESET = "cpu_small"


def model_overrides(budget: Budget, model: str) -> dict[str, Any]:
    """The overrides that make ``model`` under ``budget``: the spec's, plus the budget's model preset."""
    overrides = dict(MODEL_SPECS[model]["overrides"])
    if budget.model_preset != CONFIG_MODEL_PRESET:
        overrides["cm2.model.preset"] = budget.model_preset
    if budget.cm2_projection is not None and MODEL_SPECS[model]["config_name"] == "cm2":
        overrides["cm2.model.projection"] = budget.cm2_projection
    return overrides


def store_overrides(budget: Budget, store: str) -> dict[str, Any]:
    """The overrides of ``store``'s collection: the spec's, plus the budget's projection rule for CM2's."""
    overrides = dict(STORE_SPECS[store]["overrides"])
    if budget.cm2_projection is not None and STORE_SPECS[store]["config_name"] == "cm2":
        overrides["cm2.model.projection"] = budget.cm2_projection
    return overrides


# The store a training collects into: keyed by what the samples depend on (variant inputs, map size, episodes:
# the budget field naming how many train episodes, train_episodes unless given).
STORE_SPECS: dict[str, dict[str, Any]] = {
    "cm2": {
        "config_name": "cm2",
        "overrides": {},
        "needs_segmenter": True,
        "episodes": "cm2_train_episodes",
    },
    "cm2_gt": {"config_name": "cm2_gt", "overrides": {}, "needs_segmenter": False},
    # A superset of the cm2_gt store: episodes are taken in id order.
    "cm2_gt_scaled": {
        "config_name": "cm2_gt",
        "overrides": {},
        "needs_segmenter": False,
        "episodes": "scaled_train_episodes",
    },
    "cm2_gt_384": {
        "config_name": "cm2_gt",
        "overrides": {"cm2.model.map_size": 384},
        "needs_segmenter": False,
    },
}

# Navigation evaluations: name -> (model, tau, instructions, splits, label, tables).
NAV_EVALS: dict[str, dict[str, Any]] = {
    "cm2": dict(
        model="cm2", tau=0.5, shuffle=False, splits=SPLITS, label="CM2", groups=("table1", "stop_cm2")
    ),
    "cm2_gt": dict(
        model="cm2_gt",
        tau=0.5,
        shuffle=False,
        splits=SPLITS,
        label="CM2-GT",
        groups=("table1", "table4", "appendix"),
    ),
    # Table 3's second CM2 training navigating (the paper reports only its maps): what map attention does to SR.
    "cm2_no_map_attn": dict(
        model="cm2_no_map_attn",
        tau=0.5,
        shuffle=False,
        splits=SPLITS,
        label="CM2-w/o-MapAttn",
        groups=("table1",),
    ),
    "cm2_no_language": dict(
        model="cm2",
        tau=0.5,
        shuffle=True,
        splits=SPLITS,
        label="CM2, shuffled instructions (no-language control)",
        groups=("table1",),
    ),
    "cm2_gt_no_language": dict(
        model="cm2_gt",
        tau=0.5,
        shuffle=True,
        splits=SPLITS,
        label="CM2-GT, shuffled instructions (no-language control)",
        groups=("table1",),
    ),
    # Diagnostic, not the paper's setting: the stop rule without its confidence gate (STOP within tau of the
    # last predicted waypoint), to separate "the path leads to the goal" from "the goal confidence reaches gamma".
    "cm2_gt_gamma0": dict(
        model="cm2_gt",
        tau=0.5,
        gamma=0.0,
        shuffle=False,
        splits=SPLITS,
        label="CM2-GT, γ=0 (diagnostic: no confidence gate on STOP)",
        groups=("table1",),
    ),
    # The stop rule's tau rows on val_seen, as CM2-GT's (the paper's appendix has both splits; val_unseen would
    # cost CM2 ~2 h a row on 2 CPU cores).
    "cm2_tau1.0": dict(
        model="cm2", tau=1.0, shuffle=False, splits=("val_seen",), label="CM2, τ=1.0", groups=("stop_cm2",)
    ),
    "cm2_tau1.5": dict(
        model="cm2", tau=1.5, shuffle=False, splits=("val_seen",), label="CM2, τ=1.5", groups=("stop_cm2",)
    ),
    "cm2_gt_tau1.0": dict(
        model="cm2_gt",
        tau=1.0,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, τ=1.0",
        groups=("table4",),
    ),
    "cm2_gt_tau1.5": dict(
        model="cm2_gt",
        tau=1.5,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, τ=1.5",
        groups=("table4",),
    ),
    "cm2_gt_384": dict(
        model="cm2_gt_384",
        tau=0.5,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT-384, τ=0.5",
        groups=("table4",),
    ),
    # The data-scaling run (Budget.scaled_train_episodes / cm2_gt_scaled_updates), with its tau rows and control.
    "cm2_gt_scaled": dict(
        model="cm2_gt_scaled",
        tau=0.5,
        shuffle=False,
        splits=SPLITS,
        label="CM2-GT, scaled data",
        groups=("table1", "scaling"),
    ),
    "cm2_gt_scaled_no_language": dict(
        model="cm2_gt_scaled",
        tau=0.5,
        shuffle=True,
        splits=SPLITS,
        label="CM2-GT, scaled data, shuffled instructions",
        groups=("table1", "scaling"),
    ),
    "cm2_gt_scaled_tau1.0": dict(
        model="cm2_gt_scaled",
        tau=1.0,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, scaled data, τ=1.0",
        groups=("scaling",),
    ),
    "cm2_gt_scaled_tau1.5": dict(
        model="cm2_gt_scaled",
        tau=1.5,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, scaled data, τ=1.5",
        groups=("scaling",),
    ),
    "cm2_gt_no_p0_no_xi": dict(
        model="cm2_gt_no_p0_no_xi",
        tau=0.5,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, w/o P⁰, λξ=0",
        groups=("appendix",),
    ),
    "cm2_gt_no_p0": dict(
        model="cm2_gt_no_p0",
        tau=0.5,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, w/o P⁰",
        groups=("appendix",),
    ),
    "cm2_gt_no_xi": dict(
        model="cm2_gt_no_xi",
        tau=0.5,
        shuffle=False,
        splits=("val_seen",),
        label="CM2-GT, λξ=0",
        groups=("appendix",),
    ),
}
# The instruction controls: each model on val_unseen with one kind of changed instructions (the episodes the
# ``instruction_controls`` variant writes), compared with its row of the instructions as given. Every budget plans
# them; the small and medium default runs leave them out.
CONTROL_MODELS: dict[str, str] = {"cm2_gt": "CM2-GT", "cm2": "CM2"}
for _model, _title in CONTROL_MODELS.items():
    for _kind in CONTROL_KINDS:
        NAV_EVALS[f"{_model}_{_kind}"] = dict(
            model=_model,
            tau=0.5,
            shuffle=False,
            instructions=_kind,
            splits=("val_unseen",),
            label=f"{_title}, {CONTROL_LABELS[_kind]}",
            groups=("controls",),
        )
CONTROLS_SPLIT = "val_unseen"

MAP_EVALS: dict[str, dict[str, Any]] = {
    "map_cm2": dict(model="cm2", label="CM2", split="val_unseen"),
    "map_cm2_no_map_attn": dict(model="cm2_no_map_attn", label="CM2-w/o-MapAttn", split="val_unseen"),
    # Waypoint accuracy (PCW) of the appendix's path-prediction ablations, on GT maps of the val_seen subset.
    "map_cm2_gt": dict(model="cm2_gt", label="CM2-GT", split="val_seen"),
    "map_cm2_gt_no_p0": dict(model="cm2_gt_no_p0", label="CM2-GT, w/o P⁰", split="val_seen"),
    "map_cm2_gt_no_xi": dict(model="cm2_gt_no_xi", label="CM2-GT, λξ=0", split="val_seen"),
    "map_cm2_gt_no_p0_no_xi": dict(
        model="cm2_gt_no_p0_no_xi", label="CM2-GT, w/o P⁰, λξ=0", split="val_seen"
    ),
    # The data-scaling comparison on both splits (the goal confidence's seen / unseen gap).
    "map_cm2_gt_unseen": dict(model="cm2_gt", label="CM2-GT", split="val_unseen"),
    "map_cm2_gt_scaled": dict(model="cm2_gt_scaled", label="CM2-GT, scaled data", split="val_seen"),
    "map_cm2_gt_scaled_unseen": dict(model="cm2_gt_scaled", label="CM2-GT, scaled data", split="val_unseen"),
}
BASELINE_LABELS: dict[str, str] = {
    "random": "Random (VLN-CE)",
    "handcrafted": "Hand-crafted (VLN-CE)",
    "oracle_shortest": "Oracle: shortest path to goal",
    "oracle_reference": "Oracle: reference path (upper bound)",
}


def plan(budget: Budget, seed: int = 0, dataset: Optional[dict[str, Any]] = None) -> dict[str, Variant]:
    """Every variant of ``budget``, in an order where dependencies come first. ``dataset``: the generation
    parameters of the dataset actually used (default: the budget's)."""
    data = dict(dataset) if dataset is not None else budget.dataset.to_dict()
    out: dict[str, Variant] = {}
    for name, label in BASELINE_LABELS.items():
        # Baselines always get the protocol's 500 steps (they are cheap): exact numbers for this dataset. A capped
        # CM2 episode that runs out of steps fails, so the cap can only understate CM2 against them.
        cfg = {"agent": name, "seed": seed, "dataset": data, "episodes": -1, "max_steps": MAX_EPISODE_STEPS}
        out[name] = Variant(name, "baseline", cfg, label=label, groups=("table1",))
    cfg = {"episodes_per_split": budget.eval_episodes_per_split, "dataset": data, "seed": seed}
    out["eval_subset"] = Variant("eval_subset", "subset", cfg)
    # The controls' episodes (the subset's, with changed instructions), the facts of each and the object-search
    # agent's successes: no training, no simulator.
    cfg = {"split": CONTROLS_SPLIT, "kinds": list(CONTROL_KINDS), "seed": seed}
    out["instruction_controls"] = Variant(
        "instruction_controls", "controls_data", cfg, depends=("eval_subset",), splits=(CONTROLS_SPLIT,)
    )
    cfg = {
        "frames": budget.seg_frames,
        "updates": budget.seg_updates,
        "downsample": budget.segmenter_downsample,
        "dataset": data,
        "seed": seed,
    }
    out["segmenter"] = Variant("segmenter", "segmenter", cfg)
    store_episodes = {store: _store_episodes(budget, spec) for store, spec in STORE_SPECS.items()}
    for store, spec in STORE_SPECS.items():
        if not spec["needs_segmenter"] and not budget.gt_samples_from_store:
            continue  # CM2-GT trains on samples made from the ground truth
        cfg = {
            "config_name": spec["config_name"],
            "overrides": store_overrides(budget, store),
            "split": "train",
            "episodes": store_episodes[store],
            "dataset": data,
            "seed": seed,
        }
        if budget.spread_store_episodes:
            cfg["spread_over_scenes"] = True
        deps = ("segmenter",) if spec["needs_segmenter"] else ()
        out[f"store_{store}"] = Variant(f"store_{store}", "store", cfg, depends=deps)
    for model, spec in MODEL_SPECS.items():
        updates = int(getattr(budget, spec["updates"]))
        cfg = {
            "config_name": spec["config_name"],
            "overrides": model_overrides(budget, model),
            "updates": updates,
            "batch_size": budget.batch_size,
            "samples": updates * budget.batch_size,
            "checkpoints": budget.checkpoints,
            "train_episodes": store_episodes[spec["store"]],
            "seed": seed,
        }
        uses_store = spec["config_name"] == "cm2" or budget.gt_samples_from_store
        if not uses_store:
            cfg["data_source"] = "ground_truth"
        deps = ((f"store_{spec['store']}",) if uses_store else ()) + (
            ("segmenter",) if spec["config_name"] == "cm2" else ()
        )
        if budget.cm2_warm_start and spec["config_name"] == "cm2":
            cfg["warm_start_from"] = "model_cm2_gt"
            deps += ("model_cm2_gt",)
        out[f"model_{model}"] = Variant(f"model_{model}", "train", cfg, depends=deps)
    controls = {name: spec for name, spec in NAV_EVALS.items() if "instructions" in spec}
    for name, spec in NAV_EVALS.items():
        if name not in controls:
            out[name] = _nav_variant(name, spec, budget, seed)
    for name, spec in MAP_EVALS.items():
        cfg = {
            "model": spec["model"],
            "split": spec["split"],
            "episodes": budget.map_eval_episodes,
            "samples": budget.map_eval_samples,
            "seed": seed,
        }
        out[name] = Variant(
            name,
            "map_eval",
            cfg,
            depends=(f"model_{spec['model']}", "segmenter", "eval_subset"),
            label=spec["label"],
            splits=(spec["split"],),
            groups=("table3",),
        )
    cfg = {
        "model": "cm2",
        "episodes": budget.qualitative_episodes,
        "max_steps": budget.max_episode_steps,
        "seed": seed,
    }
    out["qualitative"] = Variant(
        "qualitative", "qualitative", cfg, depends=("model_cm2", "eval_subset"), splits=("val_unseen",)
    )
    # Last in the plan (its order is the runner's): the controls cost the most and come after the tables' rows.
    for name, spec in controls.items():
        out[name] = _nav_variant(name, spec, budget, seed)
    return out


def _nav_variant(name: str, spec: dict[str, Any], budget: Budget, seed: int) -> Variant:
    """The navigation row ``name`` of :data:`NAV_EVALS` under ``budget``."""
    cfg = {
        "model": spec["model"],
        "tau": spec["tau"],
        "shuffle": spec["shuffle"],
        "max_steps": budget.max_episode_steps,
        "seed": seed,
    }
    if "gamma" in spec:  # only where it differs from the paper's 0.6 (keeps the other hashes unchanged)
        cfg["gamma"] = spec["gamma"]
    data: tuple[str, ...] = ("eval_subset",)
    if "instructions" in spec:  # a control's episodes: named only there, so the other hashes stay
        cfg["instructions"] = spec["instructions"]
        data = ("eval_subset", "instruction_controls")
    return Variant(
        name,
        "nav_eval",
        cfg,
        depends=(f"model_{spec['model']}", *data),
        label=spec["label"],
        splits=tuple(spec["splits"]),
        groups=tuple(spec["groups"]),
    )


def _store_episodes(budget: Budget, spec: dict[str, Any]) -> int:
    """Train episodes of a store: the budget field the spec names, falling back to ``train_episodes``."""
    value = getattr(budget, spec.get("episodes", "train_episodes"))
    return int(budget.train_episodes if value is None else value)


def closure(variants: dict[str, Variant], names: list[str]) -> list[str]:
    """``names`` and everything they depend on, in plan order."""
    wanted: set[str] = set()
    stack = list(names)
    while stack:
        n = stack.pop()
        if n not in variants:
            raise KeyError(f"unknown variant {n!r}; known: {', '.join(variants)}")
        if n not in wanted:
            wanted.add(n)
            stack.extend(variants[n].depends)
    return [n for n in variants if n in wanted]
