"""The report's tables, in the paper's layout (Table 1, 3, 4 and the appendix tables) with the paper's numbers
beside ours."""

from __future__ import annotations

from collections.abc import Sequence

from experiments.common import NAV_METRICS
from experiments.reporting.cells import SPLIT_TITLES, fmt, fmt_paper, md_table
from experiments.reporting.paper import PAPER_APPENDIX_STOP, PAPER_METRICS, PAPER_TABLE1, PAPER_TABLE3
from experiments.reporting.results import Results, episodes_cell, nav_cells

TABLE1_ROWS = (
    "random",
    "handcrafted",
    "cm2",
    "cm2_gt",
    "cm2_no_map_attn",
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
            f"{episodes_cell(results, name, 'val_seen', on_subset)} / {episodes_cell(results, name, 'val_unseen', on_subset)}",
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
            episodes_cell(results, name, split),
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
