"""CM2's map inputs from the compact form that the sample store, the DataLoader and the lab sensors carry.

A compact map is uint8: the occupancy o_t as probabilities x 255 (..., 3, S, S); chi_hat as class ids
(..., S, S) or as class histograms x 255 (..., 27, S, S); a ground-truth map as class ids (..., S, S). Batches
travel to the device compact (~20x fewer bytes than float one-hots) and become floats there.
"""

from __future__ import annotations

import torch

from habitat_extensions.semantics import NUM_CM2_CLASSES

from .map_encoder import one_hot_maps


def dense_occupancy(occupancy: torch.Tensor) -> torch.Tensor:
    """o_t (..., 3, S, S): uint8 -> float / 255; a float tensor is returned as it is."""
    return occupancy if occupancy.is_floating_point() else occupancy.float() / 255.0


def dense_semantic_projection(chi: torch.Tensor, occupancy_dims: int) -> torch.Tensor:
    """chi_hat -> (..., 27, S, S) float: uint8 class ids (one dim fewer than o_t's ``occupancy_dims``) become
    one-hot maps, uint8 histograms (as many dims as o_t) / 255; a float tensor is returned as it is."""
    if chi.is_floating_point():
        return chi
    if chi.dim() == occupancy_dims:
        return chi.float() / 255.0
    return one_hot_maps(chi, NUM_CM2_CLASSES)


def class_ids(ids: torch.Tensor) -> torch.Tensor:
    """A class-id map (targets, ground-truth maps) as int64, what the losses and the map encoder index with;
    float one-hot maps are returned as they are."""
    return ids if ids.is_floating_point() else ids.long()


__all__ = ["class_ids", "dense_occupancy", "dense_semantic_projection"]
