"""The paper's numbers (LaTeX tables of Georgakis et al. 2022) that the report prints beside ours."""

from __future__ import annotations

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
# The scaled model's tau rows beside the paper's CM2-GT rows of Table 4 (the same protocol).
PAPER_TABLE4_SCALED: dict[str, tuple[float, ...]] = {
    "cm2_gt_scaled_tau1.5": PAPER_TABLE4["cm2_gt_tau1.5"],
    "cm2_gt_scaled_tau1.0": PAPER_TABLE4["cm2_gt_tau1.0"],
    "cm2_gt_scaled": PAPER_TABLE4["cm2_gt"],
}
