"""Each expectation from the brief, checked against the numbers: held / not held, and whether the difference
is beyond two binomial standard errors ('within noise' otherwise)."""

from __future__ import annotations

from typing import Any

from experiments.map_intervals import paired_map_difference
from experiments.reporting.cells import SPLIT_TITLES
from experiments.reporting.results import Results
from experiments.reporting.statistics import compare
from experiments.reporting.tables import APPENDIX_PCW_ROWS

BOTH_SPLITS = ("val_seen", "val_unseen")
Pair = tuple[str, str, str, str, float]  # (a, b, metric, split, margin): holds when a - b > margin


def verdict(parts: list[tuple[bool, bool]]) -> str:
    """parts: (holds, resolved beyond noise) per comparison."""
    if not parts:
        return "not run"
    if all(h for h, _ in parts):
        return "held" if all(r for _, r in parts) else "held (partly within noise)"
    return "not held" if any((not h) and r for h, r in parts) else "not held (within noise)"


def nav_expectation(results: Results, title: str, pairs: list[Pair]) -> dict[str, Any]:
    """An expectation over navigation rate metrics: every pair must hold (pairs with missing runs are skipped)."""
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
    return {"name": title, "verdict": verdict(parts), "evidence": evidence}


def beats_by(a: str, baselines: tuple[str, ...], margin: float) -> list[Pair]:
    """``a`` beats each baseline by ``margin`` in SR and SPL on both splits."""
    return [(a, b, m, s, margin) for b in baselines for s in BOTH_SPLITS for m in ("SR", "SPL")]


def map_attention_expectation(results: Results) -> dict[str, Any]:
    """CM2 against CM2-w/o-MapAttn on the same samples: paired 95 % intervals resampling episodes where both
    rows hold their episodes' counts (``per_episode``), the pooled differences alone otherwise."""
    name = "Map attention raises IoU, F1 and PCW"
    a, b = results.ok("map_cm2"), results.ok("map_cm2_no_map_attn")
    if not (a and b):
        return {"name": name, "verdict": "not run", "evidence": []}
    if a["metrics"].get("per_episode") and b["metrics"].get("per_episode"):
        paired = paired_map_difference(a["metrics"]["per_episode"], b["metrics"]["per_episode"])
        parts = [(d["difference"] > 0, d["ci95"][0] > 0 or d["ci95"][1] < 0) for d in paired.values()]
        ev = [
            f"{k}: CM2 − w/o-MapAttn = {100 * d['difference']:+.1f} pts (95 % CI {100 * d['ci95'][0]:+.1f} to "
            f"{100 * d['ci95'][1]:+.1f}, {d['episodes']} episodes resampled)"
            for k, d in paired.items()
        ]
        return {"name": name, "verdict": verdict(parts), "evidence": ev}
    diffs = {k: a["metrics"][k] - b["metrics"][k] for k in ("IoU", "F1", "PCW")}
    held = "held" if all(v > 0 for v in diffs.values()) else "not held"
    ev = [f"{k}: CM2 − w/o-MapAttn = {100 * v:+.1f} pts" for k, v in diffs.items()]
    return {"name": name, "verdict": held, "evidence": ev}


def auxiliary_pcw_expectation(results: Results) -> dict[str, Any]:
    full = results.ok("map_cm2_gt")
    ran = [(n, r) for n in APPENDIX_PCW_ROWS[:-1] if full and (r := results.ok(n))]
    gaps = {n: full["metrics"]["PCW"] - r["metrics"]["PCW"] for n, r in ran}
    ev = [
        f"PCW: {results.label('map_cm2_gt')} − {results.label(n)} = {100 * d:+.1f} pts"
        for n, d in gaps.items()
    ]
    held = "not run" if not gaps else ("held" if all(d > 0 for d in gaps.values()) else "not held")
    return {
        "name": "Appendix: P⁰ and λξ help waypoint prediction (PCW val_seen, CM2-GT > each ablation)",
        "verdict": held,
        "evidence": ev,
    }


def oracle_sanity_expectation(results: Results) -> dict[str, Any]:
    name = "Sanity: the reference-path oracle succeeds everywhere (SR = 100%, SPL >= 90%)"
    sanity = [results.nav("oracle_reference", sp, on_subset=False) for sp in BOTH_SPLITS]
    if not all(a is not None for a in sanity):
        return {"name": name, "verdict": "not run", "evidence": []}
    ok = all(a["SR"] == 1.0 and a["SPL"] >= 0.9 for a in sanity)
    ev = [
        f"{SPLIT_TITLES[sp]}: SR {100 * a['SR']:.1f}%, SPL {100 * a['SPL']:.1f}% over {a['num_episodes']} episodes"
        for sp, a in zip(BOTH_SPLITS, sanity)
    ]
    return {"name": name, "verdict": "held" if ok else "not held", "evidence": ev}


def check_expectations(results: Results) -> list[dict[str, Any]]:
    """Each expectation: {name, verdict, evidence}, in the report's order."""
    both = BOTH_SPLITS
    baselines = ("random", "handcrafted")
    tau_pairs: list[Pair] = [
        p
        for model in ("cm2_gt", "cm2")
        for p in (
            (model, f"{model}_tau1.5", "SR", "val_seen", -1e-9),
            (f"{model}_tau1.5", model, "SPL", "val_seen", -1e-9),
        )
    ]
    return [
        nav_expectation(
            results,
            "CM2-GT beats CM2 (SR, SPL)",
            [("cm2_gt", "cm2", m, s, 0.0) for s in both for m in ("SR", "SPL")],
        ),
        nav_expectation(
            results,
            "CM2 beats Random and Hand-crafted by a wide margin (>= 10 pts SR and SPL)",
            beats_by("cm2", baselines, 0.10),
        ),
        nav_expectation(
            results,
            "CM2-GT (the path predictor alone) beats Random and Hand-crafted by a wide margin (>= 10 pts SR and SPL)",
            beats_by("cm2_gt", baselines, 0.10),
        ),
        map_attention_expectation(results),
        auxiliary_pcw_expectation(results),
        nav_expectation(
            results,
            "Larger τ trades SR for SPL (CM2-GT and CM2, val_seen): SR(0.5) >= SR(1.5), SPL(1.5) >= SPL(0.5)",
            tau_pairs,
        ),
        nav_expectation(
            results,
            "The no-language control is clearly worse than CM2 (>= 5 pts SR)",
            [("cm2", "cm2_no_language", "SR", s, 0.05) for s in both],
        ),
        nav_expectation(
            results,
            "The no-language control is clearly worse than CM2-GT (>= 5 pts SR)",
            [("cm2_gt", "cm2_gt_no_language", "SR", s, 0.05) for s in both],
        ),
        oracle_sanity_expectation(results),
        nav_expectation(
            results,
            "Data scaling: CM2-GT on scaled data beats CM2-GT (SR, SPL)",
            [("cm2_gt_scaled", "cm2_gt", m, s, 0.0) for s in both for m in ("SR", "SPL")],
        ),
        nav_expectation(
            results,
            "Data scaling: CM2-GT on scaled data beats Random and Hand-crafted by a wide margin (>= 10 pts SR and SPL)",
            beats_by("cm2_gt_scaled", baselines, 0.10),
        ),
        nav_expectation(
            results,
            "Data scaling: larger τ trades SR for SPL (CM2-GT on scaled data, val_seen)",
            [
                ("cm2_gt_scaled", "cm2_gt_scaled_tau1.5", "SR", "val_seen", -1e-9),
                ("cm2_gt_scaled_tau1.5", "cm2_gt_scaled", "SPL", "val_seen", -1e-9),
            ],
        ),
        nav_expectation(
            results,
            "Data scaling: the no-language control is clearly worse than CM2-GT on scaled data (>= 5 pts SR)",
            [("cm2_gt_scaled", "cm2_gt_scaled_no_language", "SR", s, 0.05) for s in both],
        ),
        nav_expectation(
            results,
            "Paper Table 4: CM2-GT-384 beats CM2-GT (SR, val_seen)",
            [("cm2_gt_384", "cm2_gt", "SR", "val_seen", 0.0)],
        ),
        nav_expectation(
            results,
            "Paper appendix: P⁰ and λξ help (CM2-GT > each ablation, SR val_seen)",
            [
                ("cm2_gt", b, "SR", "val_seen", 0.0)
                for b in ("cm2_gt_no_xi", "cm2_gt_no_p0", "cm2_gt_no_p0_no_xi")
            ],
        ),
    ]
