"""The expectations of a run on the whole val_unseen split, each with its 95 % interval: CM2-GT's and CM2's success
rates against their floors (Wilson intervals), and each model against its no-language control on the same
episodes (the paired SR difference with an interval from resampling whole paths, and McNemar's exact test).

A check is "held" when the whole interval clears the bar, "not held" when the whole interval misses it, and
"within the interval" otherwise, with the point estimate's side named."""

from __future__ import annotations

from typing import Any, Optional

from experiments import paired_stats
from experiments.reporting.controls import row_successes
from experiments.reporting.results import Results
from experiments.variants import CONTROLS_SPLIT

SR_FLOORS: dict[str, float] = {"cm2_gt": 0.30, "cm2": 0.20}  # val_unseen
CONTROL_MARGIN = 0.10  # SR points above the model's no-language control


def interval_verdict(point: float, low: float, high: float, bar: float) -> str:
    """Where an estimate and its interval stand against ``bar`` (see the module's docstring)."""
    if low >= bar:
        return "held"
    if high < bar:
        return "not held"
    return f"{'held' if point >= bar else 'not held'} (within the interval)"


def _paths(results: Results) -> Optional[dict[str, str]]:
    """episode id -> path id of the controls' val_unseen episodes (None before they are written)."""
    data = results.ok("instruction_controls")
    return None if data is None else {str(f["episode_id"]): str(f["trajectory_id"]) for f in data["facts"]}


def sr_floor_check(results: Results, model: str, floor: float) -> dict[str, Any]:
    name = f"{results.label(model)} reaches SR >= {100 * floor:.0f} % on the whole {CONTROLS_SPLIT}"
    successes = row_successes(results, model)
    if successes is None:
        return {"name": name, "verdict": "not run", "evidence": []}
    row = paired_stats.success_row(successes)
    low, high = row["SR_95ci"]
    evidence = [
        f"SR {100 * row['success']:.1f} % ({row['successes']} / {row['episodes']}, 95 % CI "
        f"{100 * low:.1f}-{100 * high:.1f})"
    ]
    return {"name": name, "verdict": interval_verdict(row["success"], low, high, floor), "evidence": evidence}


def control_margin_check(results: Results, model: str, margin: float) -> dict[str, Any]:
    name = (
        f"{results.label(model)} is >= {100 * margin:.0f} SR points above its no-language control "
        f"({CONTROLS_SPLIT}, paired)"
    )
    given, control = row_successes(results, model), row_successes(results, f"{model}_no_language")
    if given is None or control is None:
        return {"name": name, "verdict": "not run", "evidence": []}
    shared = sorted(set(given) & set(control))
    if not shared:
        return {"name": name, "verdict": "not run", "evidence": ["the rows share no episode"]}
    given, control = {e: given[e] for e in shared}, {e: control[e] for e in shared}
    paths = _paths(results)
    if paths is not None and all(e in paths for e in shared):
        clusters, unit = paths, "paths"
    else:
        clusters, unit = {e: e for e in shared}, "episodes"
    difference = paired_stats.cluster_bootstrap_difference(given, control, clusters)
    test = paired_stats.mcnemar_exact(given, control)
    low, high = difference["ci95"]
    p = "< 0.001" if test["p"] < 0.001 else f"{test['p']:.3f}"
    evidence = [
        f"SR {100 * sum(given.values()) / len(shared):.1f} % against {100 * sum(control.values()) / len(shared):.1f} %"
        f" on the {len(shared)} episodes both ran: "
        f"{100 * difference['difference']:+.1f} pts (95 % CI {100 * low:+.1f} to {100 * high:+.1f}, "
        f"{difference['clusters']} {unit} resampled)",
        f"solved only as given / only with the shuffled words: {test['a_only']} / {test['b_only']}, "
        f"McNemar p {p}",
    ]
    verdict = interval_verdict(difference["difference"], low, high, margin)
    return {"name": name, "verdict": verdict, "evidence": evidence}


def whole_split_checks(results: Results) -> list[dict[str, Any]]:
    """Each check: {name, verdict, evidence}."""
    checks = [sr_floor_check(results, model, floor) for model, floor in SR_FLOORS.items()]
    checks += [control_margin_check(results, model, CONTROL_MARGIN) for model in SR_FLOORS]
    return checks


def whole_split_section(results: Results) -> list[str]:
    lines = [
        f"## Expectations on the whole {CONTROLS_SPLIT} split, with intervals",
        "",
        "Checked against the numbers, not tuned toward. 'held': the whole 95 % interval clears the bar; 'not "
        "held': the whole interval misses it; otherwise the estimate is within the interval of the bar. The "
        "control comparisons are paired on the same episodes; their interval resamples whole paths (three "
        "wordings of one path are not independent) once the controls' episode facts exist, episodes before.",
        "",
    ]
    for check in whole_split_checks(results):
        evidence = ": " + "; ".join(check["evidence"]) if check["evidence"] else ""
        lines.append(f"- **{check['name']}** — {check['verdict']}{evidence}")
    return [*lines, ""]
