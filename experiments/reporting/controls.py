"""The instruction controls' tables: each model's rows on val_unseen with changed instructions, paired with its
row of the instructions as given (:func:`experiments.instruction_controls.summarize`: McNemar's exact test and the
SR difference's intervals resampling paths and houses), split by whether the named object is unique in its house."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Optional

from experiments.instruction_controls import ROW_LABELS, summarize
from experiments.reporting.cells import md_table
from experiments.reporting.results import Results
from experiments.variants import CONTROL_KINDS, CONTROL_MODELS, CONTROLS_SPLIT

OBJECT_SEARCH = {"object_search_nearest": "success_nearest", "object_search_random": "success_random"}


def model_rows(model: str) -> dict[str, str]:
    """Control row key -> the runner's row that evaluates it for ``model``."""
    return {
        "subset": model,
        "subset_shuffled": f"{model}_no_language",
        **{kind: f"{model}_{kind}" for kind in CONTROL_KINDS},
    }


def plans_controls(variants: Optional[Sequence[str]]) -> bool:
    """Whether a budget's default variants hold a control row."""
    rows = {
        name for model in CONTROL_MODELS for key, name in model_rows(model).items() if key in CONTROL_KINDS
    }
    return bool(rows & set(variants or ()))


def row_successes(results: Results, name: str) -> Optional[dict[str, bool]]:
    """episode id -> success of a navigation row's val_unseen records (None before that split is done)."""
    r = results.runs.get(name)
    if r is None or r.get("status") not in ("ok", "partial"):
        return None
    episodes = r.get("splits", {}).get(CONTROLS_SPLIT, {}).get("episodes")
    if not episodes:
        return None
    return {str(e["episode_id"]): bool(round(float(e["metrics"]["success"]))) for e in episodes}


def controls_summary(results: Results, model: str) -> Optional[dict[str, Any]]:
    """:func:`summarize` of ``model``'s finished control rows and the object-search agent's, against its row of
    the instructions as given; None until that row and the controls' episodes exist."""
    data = results.ok("instruction_controls")
    successes = {key: row_successes(results, name) for key, name in model_rows(model).items()}
    if data is None or successes["subset"] is None:
        return None
    found = {key: row for key, row in successes.items() if row is not None}
    for key, field in OBJECT_SEARCH.items():
        found[key] = {str(r["episode_id"]): bool(r[field]) for r in data["object_search"]}
    return summarize(found, data["facts"], reference="subset")


def _share(entry: Optional[dict[str, Any]]) -> str:
    return "–" if not entry else f"{entry['successes']} / {entry['episodes']} ({100 * entry['success']:.1f})"


def _interval(ci: list[float]) -> str:
    return f"{100 * ci[0]:+.1f} to {100 * ci[1]:+.1f}"


def controls_table(summary: dict[str, Any]) -> str:
    rows = []
    for key, r in summary["rows"].items():
        lo, hi = r["SR_95ci"]
        versus = r.get("vs_reference")
        paired = ["", "", "", ""]
        if versus:
            m = versus["mcnemar"]
            p = "< 0.001" if m["p"] < 0.001 else f"{m['p']:.3f}"
            paired = [
                f"{m['a_only']} / {m['b_only']}",
                p,
                _interval(versus["difference_by_path"]["ci95"]),
                _interval(versus["difference_by_house"]["ci95"]),
            ]
        named = r["by_named_object"]
        rows.append(
            [
                ROW_LABELS.get(key, key),
                str(r["episodes"]),
                f"{100 * r['success']:.1f} ({100 * lo:.1f}-{100 * hi:.1f})",
                _share(named.get("unique")),
                _share(named.get("several")),
                *paired,
            ]
        )
    return md_table(
        [
            "row",
            "n",
            "SR % (95 % CI)",
            "object unique in house",
            "several copies",
            "as given only / this only",
            "McNemar p",
            "difference, paths resampled",
            "difference, houses resampled",
        ],
        rows,
    )


def house_table(summary: dict[str, Any]) -> str:
    houses = sorted({h for r in summary["rows"].values() for h in r["by_house"]})
    return md_table(
        ["row", *houses],
        [
            [ROW_LABELS.get(key, key), *(_share(r["by_house"].get(h)) for h in houses)]
            for key, r in summary["rows"].items()
        ],
    )


def controls_section(results: Results, planned: bool = True) -> list[str]:
    """The section, where the budget plans the controls (``planned``) or they have run."""
    if not planned and results.runs.get("instruction_controls") is None:
        return []
    L = [
        "## Instruction controls (val_unseen)",
        "",
        "The template instructions end by naming an object near the goal, so a success rate alone cannot tell route "
        "following from object search. Each row is the same model on the same val_unseen episodes with one change "
        "to the words (`experiments/instruction_controls.py`); the paired columns compare it with the "
        "instructions as given (episodes only those solved / only this row solved, McNemar's exact p, the SR "
        "difference in points with 95 % intervals from resampling whole paths, or whole houses). The scripted "
        "rows walk to the named object on the ground-truth map and stop: what object search alone reaches.",
        "",
    ]
    shown = False
    for model, title in CONTROL_MODELS.items():
        summary = controls_summary(results, model)
        if summary is None:
            continue
        shown = True
        L += [
            f"### {title}",
            "",
            controls_table(summary),
            "",
            "Successes per house:",
            "",
            house_table(summary),
            "",
        ]
    if not shown:
        L += ["Not run yet (each model's row of the instructions as given on val_unseen comes first).", ""]
    return L
