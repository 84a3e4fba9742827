"""Which o_t cells count as observed under each projection rule (the projection choice's and the projection
benchmark's observed-cell fraction), on hand-made maps."""

from __future__ import annotations

import pytest
import torch

from habitat_extensions.task.mapping import authors_occupancy_probs, observed_cells


def test_plugin_cells_are_observed_where_void_is_not_the_class() -> None:
    occupancy = torch.zeros(3, 2, 2, dtype=torch.uint8)
    occupancy[0, 0, 0] = 255  # unseen: void
    occupancy[1, 0, 1] = 255  # occupied
    occupancy[2, 1, :] = 255  # free
    assert observed_cells(occupancy, "plugin").tolist() == [[False, True], [True, True]]


def test_authors_cells_are_observed_off_the_uniform_prior_at_the_stores_resolution() -> None:
    evidence = torch.zeros(1, 2, 1, 3)
    evidence[0, 0, 0, 1] = 0.05  # a faint occupied reading: 0.344 / 0.328 / 0.328, 4 steps of 1/255 apart
    evidence[0, 1, 0, 2] = 3.0  # a strong free reading
    probs = authors_occupancy_probs(evidence)[0]
    stored = (probs * 255).round().to(torch.uint8)
    assert stored[:, 0, 0].tolist() == [85, 85, 85]
    assert observed_cells(probs, "authors").tolist() == [[False, True, True]]
    assert observed_cells(stored, "authors").tolist() == [[False, True, True]]


def test_an_unknown_rule_is_named() -> None:
    with pytest.raises(ValueError, match=r"projection rule must be one of.*'planner'"):
        observed_cells(torch.zeros(3, 1, 1), "planner")
