"""The instruction encoder's frozen-feature cache: same outputs and gradients as the uncached path, frozen blocks
run once per instruction, and a change of the frozen weights invalidates what was cached."""

from __future__ import annotations

import pytest
import torch

from cm2_habitat.models.text_encoder import FrozenFeatureCache, InstructionEncoder, _transformer_layers
from habitat_extensions.text import EMBEDDED_TEXT_MODEL


def _tokens(batch: int = 4, length: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(1000, 5000, (batch, length), generator=gen)
    mask = torch.ones(batch, length, dtype=torch.long)
    mask[1, 12:] = 0
    mask[3, 5:] = 0
    return ids, mask


@pytest.mark.parametrize("trainable_layers", [0, 1])
def test_cached_equals_uncached_with_gradients(trainable_layers: int) -> None:
    torch.manual_seed(0)
    encoder = InstructionEncoder(EMBEDDED_TEXT_MODEL, feature_dim=16, trainable_layers=trainable_layers)
    ids, mask = _tokens()
    encoder.train()
    results = []
    for cached in (False, True, True):  # uncached, cache miss, cache hit
        encoder.cache_frozen = cached
        encoder.zero_grad()
        torch.manual_seed(1)  # the trainable block's dropout draws the same numbers on both paths
        features, out_mask = encoder(ids, mask)
        features.square().sum().backward()
        grads = [p.grad.clone() for p in encoder.parameters() if p.grad is not None]
        results.append((features.detach(), grads))
    reference, reference_grads = results[0]
    assert len(reference_grads) == 2 + 16 * trainable_layers  # projection + the trainable block's tensors
    for features, grads in results[1:]:
        assert torch.equal(features, reference)
        assert all(torch.equal(a, b) for a, b in zip(grads, reference_grads))
    assert out_mask.tolist()[3] == [True] * 5 + [False] * 15
    assert encoder.frozen_cache.misses == 4 and encoder.frozen_cache.hits == 4


def test_frozen_blocks_run_once_per_instruction_and_sub_batches_match() -> None:
    encoder = InstructionEncoder(EMBEDDED_TEXT_MODEL, feature_dim=16, trainable_layers=1).eval()
    layers = _transformer_layers(encoder.transformer)
    rows_seen = {"frozen": 0, "trainable": 0}
    layers[0].register_forward_hook(
        lambda m, i, o: rows_seen.__setitem__("frozen", rows_seen["frozen"] + i[0].shape[0])
    )
    layers[-1].register_forward_hook(
        lambda m, i, o: rows_seen.__setitem__("trainable", rows_seen["trainable"] + i[0].shape[0])
    )
    ids, mask = _tokens()
    with torch.no_grad():
        full, _ = encoder(ids, mask)
        part, _ = encoder(ids[1:3], mask[1:3])
        encoder.cache_frozen = False
        uncached, _ = encoder(ids, mask)
    assert torch.equal(part, full[1:3]) and torch.equal(full, uncached)
    # 4 rows through the frozen blocks once, then 0 for the cached sub-batch, then 4 uncached.
    assert rows_seen == {"frozen": 8, "trainable": 4 + 2 + 4}


def test_changed_frozen_weights_invalidate_the_cache() -> None:
    encoder = InstructionEncoder(EMBEDDED_TEXT_MODEL, feature_dim=16, trainable_layers=0).eval()
    ids, mask = _tokens()
    with torch.no_grad():
        before, _ = encoder(ids, mask)
        state = encoder.state_dict()
        key = "transformer.encoder.layer.0.output.dense.bias"
        state[key] = state[key] + 0.5
        encoder.load_state_dict(state)  # copies in place: the version counters move
        after, _ = encoder(ids, mask)
        encoder.cache_frozen = False
        expected, _ = encoder(ids, mask)
    assert not torch.allclose(before, after)
    assert torch.equal(after, expected)


def test_cache_is_bounded_in_bytes_and_evicts_least_recent() -> None:
    cache = FrozenFeatureCache(max_bytes=3 * 4 * 10)  # three fp32 rows of 10 values
    for k in range(4):
        cache.put(k, torch.full((10,), float(k)))
    assert len(cache) == 3 and cache.nbytes == 120
    assert cache.get(0) is None and cache.get(1) is not None
    cache.put(4, torch.zeros(10))  # 2 was the least recently used
    assert cache.get(2) is None and cache.get(1) is not None and cache.get(4) is not None
