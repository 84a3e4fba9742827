"""``results/README.md`` (+ ``summary_<budget>.json``, figures) from the cached variant results.

Tables follow the paper's layout (Table 1, 3, 4 and the appendix tables), with the paper's numbers beside ours,
and each expectation from the brief is checked against the numbers (with a binomial standard error, so a
difference that small samples cannot resolve is called so).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

from experiments.common import NAV_METRICS, PERCENT_METRICS, atomic_write_json, atomic_write_text

SPLIT_TITLES = {"val_seen": "Val-Seen", "val_unseen": "Val-Unseen"}
PAPER_METRICS = ("TL", "NE", "OS", "SR", "SPL")

# The paper's numbers (LaTeX tables of Georgakis et al. 2022), percent for OS / SR / SPL / IoU / F1 / PCW.
PAPER_TABLE1: dict[str, dict[str, tuple[float, ...]]] = {
    "cm2": {"val_seen": (12.05, 6.10, 50.7, 42.9, 34.8), "val_unseen": (11.54, 7.02, 41.5, 34.3, 27.6)},
    "cm2_gt": {"val_seen": (12.60, 4.81, 58.3, 52.8, 41.8), "val_unseen": (10.68, 6.23, 41.3, 37.0, 30.6)},
}
PAPER_TABLE3: dict[str, tuple[float, float, float]] = {
    "map_cm2_no_map_attn": (21.2, 33.2, 71.1),
    "map_cm2": (28.3, 42.2, 76.5),
}
PAPER_TABLE4: dict[str, tuple[float, ...]] = {  # val_seen
    "cm2_gt_tau1.5": (10.18, 5.01, 53.6, 49.5, 45.1),
    "cm2_gt_tau1.0": (11.48, 4.94, 56.4, 51.9, 43.8),
    "cm2_gt": (12.60, 4.81, 58.3, 52.8, 41.8),
    "cm2_gt_384": (12.89, 4.52, 66.4, 58.4, 46.7),
}
PAPER_APPENDIX_AUX: dict[str, tuple[float, ...]] = {  # val_seen
    "cm2_gt_no_p0_no_xi": (9.37, 6.80, 32.9, 29.3, 22.2),
    "cm2_gt_no_p0": (10.62, 6.18, 38.4, 34.3, 26.5),
    "cm2_gt_no_xi": (12.61, 5.04, 54.3, 49.1, 39.0),
    "cm2_gt": (12.60, 4.81, 58.3, 52.8, 41.8),
}
PAPER_APPENDIX_STOP: dict[str, dict[str, tuple[float, ...]]] = {
    "cm2_tau1.5": {"val_seen": (9.54, 6.06, 42.4, 38.8, 34.6), "val_unseen": (9.07, 7.01, 35.2, 31.3, 27.7)},
    "cm2_tau1.0": {
        "val_seen": (10.72, 5.88, 49.2, 42.6, 35.9),
        "val_unseen": (10.04, 7.09, 39.0, 33.3, 27.9),
    },
    "cm2": {"val_seen": (12.05, 6.10, 50.7, 42.9, 34.8), "val_unseen": (11.53, 7.02, 41.5, 34.3, 27.6)},
}

COMPARABILITY = """\
**What is comparable and what is not.** The numbers below come from the *embedded* benchmark, not from
VLN-CE on Matterport3D: procedurally generated MP3D-like houses (4-10 rooms, mpcat40 objects) rendered by a
CPU rasteriser, and template instructions over a ~100-word vocabulary (31 words on average; R2R's are
free-form English with ~3K words). Episodes follow R2R-CE's protocol (5-15 m geodesic paths, 4-7 reference
nodes, success = STOP within 3 m, 500-step budget, 0.25 m / 15° actions, 90° HFOV RGB-D), and the metrics are
VLN-CE's definitions (nDTW with exact DTW). What carries over is the *shape* of the results -- orderings and
gaps between variants; absolute values do not: the houses are smaller and more regular than MP3D scans, the
instructions are more literal, and the CPU budgets (`small`, `medium`) train each model on 800 to 64K samples
instead of the paper's ~700K (CM2) / ~500K (CM2-GT). The paper's numbers are printed beside ours only as a reference
point. Baseline rows need no training and are exact for this dataset; their rows on the evaluation subset
use the very episodes the CM2 variants were evaluated on."""


# ----------------------------------------------------------------------------------------------- format
def fmt(name: str, value: Any) -> str:
    """A metric cell: TL / NE in metres with 2 decimals, rates in percent with 1 decimal, '–' when missing."""
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        return "–"
    if name in PERCENT_METRICS:
        return f"{100.0 * float(value):.1f}"
    return f"{float(value):.2f}"


def fmt_paper(values: Optional[Sequence[float]], metrics: Sequence[str] = PAPER_METRICS) -> list[str]:
    """Paper cells (already in percent) for ``metrics``; nDTW / SDTW were not reported."""
    if values is None:
        return ["–"] * len(metrics)
    lookup = dict(zip(PAPER_METRICS, values))
    return [
        ("–" if m not in lookup else (f"{lookup[m]:.2f}" if m in ("TL", "NE") else f"{lookup[m]:.1f}"))
        for m in metrics
    ]


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align_first_left: bool = True) -> str:
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join([":---" if align_first_left and i == 0 else "---:" for i in range(len(header))]) + "|",
    ]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- data
class Results:
    """The cached results of one budget, read from ``<out>/runs/<budget>/*.json``."""

    def __init__(self, runs: dict[str, dict[str, Any]], labels: Optional[dict[str, str]] = None) -> None:
        self.runs = runs
        self.labels = labels or {}

    @classmethod
    def load(
        cls,
        folder: Path,
        valid_hashes: Optional[dict[str, str]] = None,
        labels: Optional[dict[str, str]] = None,
    ) -> Results:
        """Every ``*.json`` in ``folder``; with ``valid_hashes``, a result whose hash differs counts as stale."""
        runs: dict[str, dict[str, Any]] = {}
        for path in sorted(folder.glob("*.json")):
            try:
                r = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            name = r.get("name", path.stem)
            if (
                valid_hashes is not None
                and name in valid_hashes
                and r.get("config_hash") != valid_hashes[name]
            ):
                r = {**r, "status": "stale"}
            runs[name] = r
        return cls(runs, labels)

    def ok(self, name: str) -> Optional[dict[str, Any]]:
        r = self.runs.get(name)
        return r if r is not None and r.get("status") == "ok" else None

    def status(self, name: str) -> str:
        r = self.runs.get(name)
        return "not run" if r is None else str(r.get("status", "?"))

    def subset_ids(self, split: str) -> Optional[list[str]]:
        sub = self.ok("eval_subset")
        if sub is None:
            return None
        return [str(i) for i in sub["splits"].get(split, {}).get("episode_ids", [])] or None

    def nav(self, name: str, split: str, on_subset: bool = True) -> Optional[dict[str, Any]]:
        """Aggregate metrics of a baseline or a CM2 evaluation on ``split`` (baselines: on the evaluation
        subset's episodes when ``on_subset`` and the subset exists)."""
        from experiments.baselines import aggregate

        r = self.ok(name)
        if r is None or split not in r.get("splits", {}):
            return None
        s = r["splits"][split]
        if r.get("kind") == "baseline" and s.get("episodes"):
            ids = self.subset_ids(split) if on_subset else None
            return aggregate(s["episodes"], ids)
        return s["aggregate"]

    def label(self, name: str) -> str:
        r = self.runs.get(name) or {}
        return self.labels.get(name) or r.get("label") or name


def nav_cells(
    results: Results, name: str, split: str, metrics: Sequence[str] = NAV_METRICS, on_subset: bool = True
) -> list[str]:
    agg = results.nav(name, split, on_subset)
    if agg is None:
        st = results.status(name)
        return [("failed" if st == "failed" else "–")] * len(metrics)
    return [fmt(m, agg.get(m)) for m in metrics]


def _n(results: Results, name: str, split: str, on_subset: bool = True) -> str:
    agg = results.nav(name, split, on_subset)
    return str(agg.get("num_episodes", "–")) if agg else "–"


# ----------------------------------------------------------------------------------------------- tables
TABLE1_ROWS = (
    "random",
    "handcrafted",
    "cm2",
    "cm2_gt",
    "cm2_no_language",
    "cm2_gt_no_language",
    "cm2_gt_gamma0",
    "oracle_shortest",
    "oracle_reference",
)


def table1(
    results: Results, on_subset: bool = True, rows: Sequence[str] = TABLE1_ROWS, paper: bool = True
) -> str:
    """Table 1 layout: TL NE OS SR SPL (+ nDTW SDTW) for Val-Seen | Val-Unseen."""
    header = ["Method", "n (seen/unseen)"]
    for split in ("val_seen", "val_unseen"):
        header += [f"{m} {SPLIT_TITLES[split]}" for m in NAV_METRICS]
    body = []
    if paper:
        for key, label in (("cm2", "CM2 (paper, VLN-CE)"), ("cm2_gt", "CM2-GT (paper, VLN-CE)")):
            cells = [f"*{label}*", "– / –"]
            for split in ("val_seen", "val_unseen"):
                cells += [
                    f"*{c}*" if c != "–" else c for c in fmt_paper(PAPER_TABLE1[key][split], NAV_METRICS)
                ]
            body.append(cells)
    for name in rows:
        cells = [
            results.label(name),
            f"{_n(results, name, 'val_seen', on_subset)} / {_n(results, name, 'val_unseen', on_subset)}",
        ]
        for split in ("val_seen", "val_unseen"):
            cells += nav_cells(results, name, split, on_subset=on_subset)
        body.append(cells)
    return md_table(header, body)


def table3(results: Results) -> str:
    header = ["", "IoU (%)", "F1 (%)", "PCW (%)", "paper IoU", "paper F1", "paper PCW", "samples", "split"]
    body = []
    for name in ("map_cm2_no_map_attn", "map_cm2"):
        r = results.ok(name)
        m = r["metrics"] if r else {}
        paper = PAPER_TABLE3[name]
        cells = [results.label(name)] + [
            fmt(k, m.get(k)) if r else ("failed" if results.status(name) == "failed" else "–")
            for k in ("IoU", "F1", "PCW")
        ]
        cells += [f"{v:.1f}" for v in paper] + [str(m.get("num_samples", "–")), (r or {}).get("split", "–")]
        body.append(cells)
    return md_table(header, body)


APPENDIX_PCW_ROWS: tuple[str, ...] = (
    "map_cm2_gt_no_p0_no_xi",
    "map_cm2_gt_no_p0",
    "map_cm2_gt_no_xi",
    "map_cm2_gt",
)


def pcw_table(results: Results, rows: Sequence[str] = APPENDIX_PCW_ROWS) -> str:
    """Waypoint accuracy of path predictors (PCW over visible waypoints, and for the goal, the last) and the
    goal confidence the stop rule reads, on samples within 1 m of the goal: mean, max, share above gamma."""
    header = [
        "",
        "PCW (%)",
        "goal PCW (%)",
        "goal conf. ≤1 m: mean",
        "max",
        "> γ (%)",
        "n ≤1 m",
        "samples",
        "split",
    ]
    body = []
    for name in rows:
        r = results.ok(name)
        m = r["metrics"] if r else {}
        missing = "failed" if results.status(name) == "failed" else "–"
        per_wp = m.get("per_waypoint_PCW") or [None]
        goal = m.get("goal_confidence_near_goal") or {}
        conf = [fmt("confidence", goal.get("mean")), fmt("confidence", goal.get("max"))]
        conf.append(fmt("PCW", goal.get("above_gamma")))
        body.append(
            [
                results.label(name),
                fmt("PCW", m.get("PCW")) if r else missing,
                fmt("PCW", per_wp[-1]) if r else missing,
                *(conf if r else [missing] * 3),
                str(goal.get("count", "–")),
                str(m.get("num_samples", "–")),
                (r or {}).get("split", "–"),
            ]
        )
    return md_table(header, body)


def split_table(
    results: Results, rows: Sequence[str], split: str, paper: dict[str, tuple[float, ...]]
) -> str:
    """One split, ours beside the paper's: TL NE OS SR SPL nDTW SDTW | paper TL NE OS SR SPL."""
    header = ["", "n", *NAV_METRICS, *[f"paper {m}" for m in PAPER_METRICS]]
    body = [
        [
            results.label(name),
            _n(results, name, split),
            *nav_cells(results, name, split),
            *fmt_paper(paper.get(name)),
        ]
        for name in rows
    ]
    return md_table(header, body)


SCALING_PCW_ROWS: tuple[str, ...] = (
    "map_cm2_gt",
    "map_cm2_gt_unseen",
    "map_cm2_gt_scaled",
    "map_cm2_gt_scaled_unseen",
)
# The scaled model's tau rows beside the paper's CM2-GT rows of Table 4 (the same protocol).
PAPER_TABLE4_SCALED: dict[str, tuple[float, ...]] = {
    "cm2_gt_scaled_tau1.5": PAPER_TABLE4["cm2_gt_tau1.5"],
    "cm2_gt_scaled_tau1.0": PAPER_TABLE4["cm2_gt_tau1.0"],
    "cm2_gt_scaled": PAPER_TABLE4["cm2_gt"],
}


def scaling_section(results: Results, budget: Any) -> list[str]:
    """The data-scaling run (not in the paper): CM2-GT retrained on more episodes and samples."""
    episodes, updates, batch = budget.scaled_train_episodes, budget.cm2_gt_scaled_updates, budget.batch_size
    return [
        "## Data scaling (beyond the paper) — CM2-GT on more train episodes and samples",
        "",
        f"CM2-GT trained again from scratch, like CM2-GT but on {episodes} collected train episodes (CM2-GT: "
        f"{budget.train_episodes}) for {updates:,} updates × {batch} = {updates * batch:,} samples (CM2-GT: "
        f"{budget.cm2_gt_updates * batch:,}); same seed, evaluation subset and controller (τ = 0.5, γ = 0.6 unless "
        "named).",
        "",
        table1(
            results,
            rows=("cm2_gt", "cm2_gt_scaled", "cm2_gt_no_language", "cm2_gt_scaled_no_language"),
            paper=False,
        ),
        "",
        "Stop threshold τ (Val-Seen), beside the paper's CM2-GT rows of Table 4:",
        "",
        split_table(
            results,
            ("cm2_gt_scaled_tau1.5", "cm2_gt_scaled_tau1.0", "cm2_gt_scaled"),
            "val_seen",
            PAPER_TABLE4_SCALED,
        ),
        "",
        "Waypoints and goal confidence on the samples of the subset's reference paths, both splits (GT maps):",
        "",
        pcw_table(results, SCALING_PCW_ROWS),
        "",
    ]


def stop_table(results: Results) -> str:
    rows = ("cm2_tau1.5", "cm2_tau1.0", "cm2")
    header = ["", *[f"{m} {SPLIT_TITLES[s]}" for s in ("val_seen", "val_unseen") for m in PAPER_METRICS]]
    body = []
    for name in rows:
        label = results.label(name) if name != "cm2" else "CM2, τ=0.5"
        body.append(
            [
                label,
                *[c for s in ("val_seen", "val_unseen") for c in nav_cells(results, name, s, PAPER_METRICS)],
            ]
        )
        body.append(
            [
                f"*paper: {label}*",
                *[c for s in ("val_seen", "val_unseen") for c in fmt_paper(PAPER_APPENDIX_STOP[name][s])],
            ]
        )
    return md_table(header, body)


# ----------------------------------------------------------------------------------------------- checks
def _se(p: float, n: int) -> float:
    return math.sqrt(max(p * (1 - p), 1e-12) / max(n, 1))


def compare(results: Results, a: str, b: str, metric: str, split: str) -> Optional[tuple[float, float]]:
    """(a - b, 2 x standard error of the difference) of a rate metric; None when either is missing."""
    x, y = results.nav(a, split), results.nav(b, split)
    if x is None or y is None or not all(math.isfinite(v.get(metric, math.nan)) for v in (x, y)):
        return None
    diff = float(x[metric]) - float(y[metric])
    noise = 2 * math.sqrt(_se(x[metric], x["num_episodes"]) ** 2 + _se(y[metric], y["num_episodes"]) ** 2)
    return diff, noise


def _verdict(parts: list[tuple[bool, bool]]) -> str:
    """parts: (holds, resolved beyond noise) per comparison."""
    if not parts:
        return "not run"
    if all(h for h, _ in parts):
        return "held" if all(r for _, r in parts) else "held (partly within noise)"
    return "not held" if any((not h) and r for h, r in parts) else "not held (within noise)"


def check_expectations(results: Results) -> list[dict[str, Any]]:
    """Each expectation: {name, verdict, evidence}."""
    out = []

    def nav_check(title: str, pairs: list[tuple[str, str, str, str, float]]) -> None:
        # pairs: (a, b, metric, split, margin): holds when a - b > margin.
        parts, evidence = [], []
        for a, b, metric, split, margin in pairs:
            c = compare(results, a, b, metric, split)
            if c is None:
                continue
            diff, noise = c
            parts.append((diff > margin, abs(diff - margin) > noise))
            evidence.append(
                f"{metric} {SPLIT_TITLES[split]}: {results.label(a)} − {results.label(b)} = "
                f"{100 * diff:+.1f} pts (2 SE ±{100 * noise:.1f})"
            )
        out.append({"name": title, "verdict": _verdict(parts), "evidence": evidence})

    both = ("val_seen", "val_unseen")
    nav_check(
        "CM2-GT beats CM2 (SR, SPL)", [("cm2_gt", "cm2", m, s, 0.0) for s in both for m in ("SR", "SPL")]
    )
    nav_check(
        "CM2 beats Random and Hand-crafted by a wide margin (>= 10 pts SR and SPL)",
        [("cm2", b, m, s, 0.10) for b in ("random", "handcrafted") for s in both for m in ("SR", "SPL")],
    )
    nav_check(
        "CM2-GT (the path predictor alone) beats Random and Hand-crafted by a wide margin (>= 10 pts SR and SPL)",
        [("cm2_gt", b, m, s, 0.10) for b in ("random", "handcrafted") for s in both for m in ("SR", "SPL")],
    )
    # Map attention: no sampling noise model for IoU over pixels; compare directly.
    a, b = results.ok("map_cm2"), results.ok("map_cm2_no_map_attn")
    if a and b:
        diffs = {k: a["metrics"][k] - b["metrics"][k] for k in ("IoU", "F1", "PCW")}
        verdict = "held" if all(v > 0 for v in diffs.values()) else "not held"
        ev = [f"{k}: CM2 − w/o-MapAttn = {100 * v:+.1f} pts" for k, v in diffs.items()]
    else:
        verdict, ev = "not run", []
    out.append({"name": "Map attention raises IoU, F1 and PCW", "verdict": verdict, "evidence": ev})
    full = results.ok("map_cm2_gt")
    ran = [(n, r) for n in APPENDIX_PCW_ROWS[:-1] if full and (r := results.ok(n))]
    gaps = {n: full["metrics"]["PCW"] - r["metrics"]["PCW"] for n, r in ran}
    ev = [
        f"PCW: {results.label('map_cm2_gt')} − {results.label(n)} = {100 * d:+.1f} pts"
        for n, d in gaps.items()
    ]
    verdict = "not run" if not gaps else ("held" if all(d > 0 for d in gaps.values()) else "not held")
    out.append(
        {
            "name": "Appendix: P⁰ and λξ help waypoint prediction (PCW val_seen, CM2-GT > each ablation)",
            "verdict": verdict,
            "evidence": ev,
        }
    )
    nav_check(
        "Larger τ trades SR for SPL (CM2-GT val_seen; CM2 both splits): SR(0.5) >= SR(1.5), SPL(1.5) >= SPL(0.5)",
        [
            ("cm2_gt", "cm2_gt_tau1.5", "SR", "val_seen", -1e-9),
            ("cm2_gt_tau1.5", "cm2_gt", "SPL", "val_seen", -1e-9),
        ]
        + [
            p
            for s in both
            for p in (("cm2", "cm2_tau1.5", "SR", s, -1e-9), ("cm2_tau1.5", "cm2", "SPL", s, -1e-9))
        ],
    )
    nav_check(
        "The no-language control is clearly worse than CM2 (>= 5 pts SR)",
        [("cm2", "cm2_no_language", "SR", s, 0.05) for s in both],
    )
    nav_check(
        "The no-language control is clearly worse than CM2-GT (>= 5 pts SR)",
        [("cm2_gt", "cm2_gt_no_language", "SR", s, 0.05) for s in both],
    )
    sanity = [results.nav("oracle_reference", sp, on_subset=False) for sp in both]
    if all(a is not None for a in sanity):
        ok = all(a["SR"] == 1.0 and a["SPL"] >= 0.9 for a in sanity)
        ev = [
            f"{SPLIT_TITLES[sp]}: SR {100 * a['SR']:.1f}%, SPL {100 * a['SPL']:.1f}% over {a['num_episodes']} episodes"
            for sp, a in zip(both, sanity)
        ]
        out.append(
            {
                "name": "Sanity: the reference-path oracle succeeds everywhere (SR = 100%, SPL >= 90%)",
                "verdict": "held" if ok else "not held",
                "evidence": ev,
            }
        )
    else:
        out.append(
            {
                "name": "Sanity: the reference-path oracle succeeds everywhere (SR = 100%, SPL >= 90%)",
                "verdict": "not run",
                "evidence": [],
            }
        )
    nav_check(
        "Data scaling: CM2-GT on scaled data beats CM2-GT (SR, SPL)",
        [("cm2_gt_scaled", "cm2_gt", m, s, 0.0) for s in both for m in ("SR", "SPL")],
    )
    nav_check(
        "Data scaling: CM2-GT on scaled data beats Random and Hand-crafted by a wide margin (>= 10 pts SR and SPL)",
        [
            ("cm2_gt_scaled", b, m, s, 0.10)
            for b in ("random", "handcrafted")
            for s in both
            for m in ("SR", "SPL")
        ],
    )
    nav_check(
        "Data scaling: larger τ trades SR for SPL (CM2-GT on scaled data, val_seen)",
        [
            ("cm2_gt_scaled", "cm2_gt_scaled_tau1.5", "SR", "val_seen", -1e-9),
            ("cm2_gt_scaled_tau1.5", "cm2_gt_scaled", "SPL", "val_seen", -1e-9),
        ],
    )
    nav_check(
        "Data scaling: the no-language control is clearly worse than CM2-GT on scaled data (>= 5 pts SR)",
        [("cm2_gt_scaled", "cm2_gt_scaled_no_language", "SR", s, 0.05) for s in both],
    )
    nav_check(
        "Paper Table 4: CM2-GT-384 beats CM2-GT (SR, val_seen)",
        [("cm2_gt_384", "cm2_gt", "SR", "val_seen", 0.0)],
    )
    nav_check(
        "Paper appendix: P⁰ and λξ help (CM2-GT > each ablation, SR val_seen)",
        [
            ("cm2_gt", b, "SR", "val_seen", 0.0)
            for b in ("cm2_gt_no_xi", "cm2_gt_no_p0", "cm2_gt_no_p0_no_xi")
        ],
    )
    return out


# ----------------------------------------------------------------------------------------------- writer
def _rel(path: str, out: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(out.resolve()))
    except ValueError:
        return path


def render(
    results: Results,
    budget: Any,
    out: Path,
    notes: str = "",
    figures: Optional[dict[str, Any]] = None,
    dataset_stats: Optional[dict[str, Any]] = None,
) -> str:
    """The README text (pure: no files written)."""
    figures = figures or {}
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    wall = sum(float(r.get("wall_s", 0.0)) for r in results.runs.values() if r.get("status") == "ok")
    L: list[str] = [f"# CM2 on the embedded benchmark — `{budget.name}` budget", ""]
    L += [
        f"Generated by `python -m experiments.run --budget {budget.name}` ({now}; {platform.machine()}, "
        f"Python {platform.python_version()}). Wall time of the cached runs: {wall / 60:.1f} min. "
        f"Paper: Georgakis et al., *Cross-modal Map Learning for Vision and Language Navigation*, CVPR 2022.",
        "",
    ]
    if getattr(budget, "notes", ""):
        L += [f"Budget: {budget.notes}", ""]
    L += [
        f"Model preset: `{budget.model_preset}` (docs/fidelity.md compares it with the paper's network).",
        "",
    ]
    if dataset_stats:
        params = dataset_stats.get("params", budget.dataset.to_dict())
        eps = dataset_stats.get("episodes", {})
        L += [
            f"Dataset: {params.get('scenes', '?')} houses × {params.get('episodes_per_scene', '?')} episodes "
            f"(seed {params.get('seed', '?')}): "
            + ", ".join(f"{k} {v}" for k, v in eps.items())
            + f"; instructions {dataset_stats.get('instruction_words_mean', math.nan):.1f} words, vocabulary "
            f"{dataset_stats.get('vocab_size', '–')}; mean geodesic {dataset_stats.get('geodesic_m_mean', math.nan):.2f} m.",
            "",
        ]
    L += [COMPARABILITY, ""]
    sizes = []
    for split in ("val_seen", "val_unseen"):
        ids = results.subset_ids(split)
        if ids:
            sizes.append(f"{SPLIT_TITLES[split]} {len(ids)}")
    subset_note = (
        (
            f"CM2 variants are evaluated on a fixed subset spread over scenes ({', '.join(sizes)} episodes, one "
            "instruction per path); every row of this table is on those episodes."
        )
        if sizes
        else ("The evaluation subset has not been built yet: baseline rows are on every episode.")
    )
    L += [
        "## Table 1 analogue — VLN on Val-Seen / Val-Unseen",
        "",
        subset_note,
        "TL, NE in metres; OS, SR, SPL, nDTW, SDTW in %. Paper rows (italic) are VLN-CE/MP3D numbers."
        + (
            f" CM2 rows ran with episodes capped at {budget.max_episode_steps} steps (baselines: the protocol's 500;"
            " a capped episode that has not stopped fails, so the cap can only lower CM2's SR)."
            if getattr(budget, "max_episode_steps", 500) != 500
            else ""
        ),
        "",
        table1(results, on_subset=True),
        "",
    ]
    L += [
        "Baselines on **every** episode of the splits (no subset):",
        "",
        table1(
            results,
            on_subset=False,
            rows=("random", "handcrafted", "oracle_shortest", "oracle_reference"),
            paper=False,
        ),
        "",
    ]
    tr = (results.ok("random") or {}).get("train_statistics")
    if tr:
        p = tr["action_probs"]
        L += [
            f"Random agent: actions sampled from this dataset's train oracle action distribution (VLN-CE's "
            f"definition): STOP {p[0]:.3f}, FORWARD {p[1]:.3f}, LEFT {p[2]:.3f}, RIGHT {p[3]:.3f} (VLN-CE's R2R "
            f"values: 0.02 / 0.68 / 0.15 / 0.15). Hand-crafted: uniform 0-24 right turns, then "
            f"{tr['forward_steps']} forward steps (train mean oracle path {tr['mean_path_length_m']:.2f} m / 0.25 m; "
            "VLN-CE: 37), then STOP. Seeds are per episode (seed, episode id).",
            "",
        ]
    L += [
        "## Table 3 analogue — effect of map attention on map and waypoint prediction",
        "",
        "Semantic IoU / F1: means over the 27 classes present, on the predicted egocentric maps of validation "
        "samples collected along the reference paths (CM2 inputs from the pretrained segmenter); PCW: waypoints "
        "within 1.92 m of the ground truth (visible waypoints).",
        "",
        table3(results),
        "",
        "Waypoints and goal confidence of the same models (the goal confidence is what the stop rule compares "
        "with γ = 0.6, here on samples within 1 m of the goal, where stopping is due):",
        "",
        pcw_table(results, ("map_cm2_no_map_attn", "map_cm2")),
        "",
    ]
    L += [
        "## Table 4 analogue — stop threshold τ and map size (Val-Seen, CM2-GT)",
        "",
        split_table(
            results, ("cm2_gt_tau1.5", "cm2_gt_tau1.0", "cm2_gt", "cm2_gt_384"), "val_seen", PAPER_TABLE4
        ),
        "",
    ]
    L += [
        "## Appendix analogues",
        "",
        "Path-prediction ablation (Val-Seen, CM2-GT):",
        "",
        split_table(
            results,
            ("cm2_gt_no_p0_no_xi", "cm2_gt_no_p0", "cm2_gt_no_xi", "cm2_gt"),
            "val_seen",
            PAPER_APPENDIX_AUX,
        ),
        "",
        "Waypoint accuracy of the same models on the samples of the Val-Seen subset's reference paths (GT maps; "
        "PCW: waypoints within 1.92 m of the ground truth; the paper reports navigation metrics only):",
        "",
        pcw_table(results),
        "",
        "Stop threshold for CM2 (no GT map), both splits:",
        "",
        stop_table(results),
        "",
    ]
    L += scaling_section(results, budget)
    L += [
        "## Expectations",
        "",
        "Checked against the numbers above, not tuned toward. A difference is "
        "'within noise' when it is smaller than two binomial standard errors at these episode counts.",
        "",
    ]
    for e in check_expectations(results):
        L.append(
            f"- **{e['name']}** — {e['verdict']}" + (": " + "; ".join(e["evidence"]) if e["evidence"] else "")
        )
    L.append("")
    if notes.strip():
        L += ["## Investigation notes", "", notes.strip(), ""]
    L += ["## Figures", ""]
    if figures.get("learning_curves"):
        L += [
            "Learning curves (train batches; samples = updates × batch size):",
            "",
            f"![learning curves]({_rel(figures['learning_curves'], out)})",
            "",
        ]
    for key, title in (
        ("attention", "Cross-modal path attention for a landmark word (Sec. 4.3 analogue)"),
        ("episodes", "Navigation episode (RGB | predicted map + waypoints | attention | top-down path)"),
    ):
        if figures.get(key):
            L += [f"{title}:", ""] + [f"![{key}]({_rel(p, out)})" for p in figures[key]] + [""]
    if not any(figures.values()):
        L += ["No figures yet (they come from the trained models).", ""]
    L += [
        "## Runs",
        "",
        md_table(
            ["variant", "kind", "status", "wall (s)", "config hash"],
            [
                [
                    n,
                    r.get("kind", "?"),
                    r.get("status", "?"),
                    f"{float(r.get('wall_s', 0)):.0f}",
                    f"`{r.get('config_hash', '')}`",
                ]
                for n, r in results.runs.items()
            ],
        ),
        "",
    ]
    failed = [(n, r) for n, r in results.runs.items() if r.get("status") == "failed"]
    for n, r in failed:
        L += [f"- `{n}` failed: `{str(r.get('error', ''))[:400]}`"]
    return "\n".join(L).rstrip() + "\n"


def summary(results: Results) -> dict[str, Any]:
    """Numbers of every table, for machines."""
    nav = {
        n: {s: results.nav(n, s) for s in ("val_seen", "val_unseen") if results.nav(n, s) is not None}
        for n, r in results.runs.items()
        if r.get("kind") in ("baseline", "nav_eval")
    }
    maps = {
        n: results.ok(n)["metrics"]
        for n, r in results.runs.items()
        if r.get("kind") == "map_eval" and results.ok(n)
    }
    return {
        "navigation": nav,
        "map": maps,
        "expectations": check_expectations(results),
        "status": {n: r.get("status") for n, r in results.runs.items()},
    }


def write_report(runner: Any, out: Path) -> Path:
    """Render ``out/README.md``, ``out/summary_<budget>.json`` and the learning-curve plot from cached runs."""
    from experiments import figures as figs

    budget = runner.budget
    hashes = {n: runner.full_hash(n) for n in runner.variants}
    labels = {n: v.label for n, v in runner.variants.items() if v.label}
    results = Results.load(out / "runs" / budget.name, hashes, labels)
    curves = {
        n.removeprefix("model_"): r.get("curves", {})
        for n, r in results.runs.items()
        if r.get("kind") == "train" and r.get("status") == "ok"
    }
    found: dict[str, Any] = {
        "learning_curves": figs.learning_curves_png(curves, out / "figures" / "learning_curves.png")
    }
    found["attention"] = (results.ok("map_cm2") or {}).get("figures", [])
    found["episodes"] = (results.ok("qualitative") or {}).get("figures", [])
    notes_path = out / f"notes_{budget.name}.md"
    notes = notes_path.read_text() if notes_path.is_file() else ""
    stats = None
    manifest = runner.paths.dataset_dir / "manifest.json"
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        stats = {**m.get("statistics", {}), "params": m.get("params", {})}
    text = render(results, budget, out, notes, found, stats)
    atomic_write_text(out / "README.md", text)
    atomic_write_json(out / f"summary_{budget.name}.json", summary(results))
    return out / "README.md"
