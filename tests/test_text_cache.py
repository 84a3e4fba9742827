"""The instruction encoder's frozen-feature cache: each instruction's frozen features are a function of its
tokens alone (not of its batch-mates or the batch's padding), the frozen blocks run once per instruction, the
outputs and gradients match the uncached path, and a change of the frozen weights invalidates the cache."""

from __future__ import annotations

import pytest
import torch

from cm2_habitat.models.text_encoder import FrozenFeatureCache, InstructionEncoder, _transformer_layers
from habitat_extensions.text import EMBEDDED_TEXT_MODEL


def _tokens(batch: int = 4, length: int = 20, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    ids = torch.randint(1000, 5000, (batch, length), generator=gen)
    mask = torch.ones(batch, length, dtype=torch.long)
    mask[1, 12:] = 0
    mask[batch - 1, 5:] = 0
    return ids * mask, mask


def _encoder(trainable_layers: int) -> InstructionEncoder:
    torch.manual_seed(0)
    return InstructionEncoder(EMBEDDED_TEXT_MODEL, feature_dim=16, trainable_layers=trainable_layers)


@pytest.mark.parametrize("trainable_layers", [0, 1])
def test_cached_matches_uncached_with_gradients(trainable_layers: int) -> None:
    encoder = _encoder(trainable_layers).train()
    ids, mask = _tokens()
    results = []
    for cached in (False, True, True):  # uncached, cache miss, cache hit
        encoder.cache_frozen = cached
        encoder.zero_grad()
        torch.manual_seed(1)  # the trainable block's dropout draws the same numbers on every path
        features, out_mask = encoder(ids, mask)
        features = features * out_mask[..., None]  # padding carries no meaning
        features.square().sum().backward()
        grads = [p.grad.clone() for p in encoder.parameters() if p.grad is not None]
        results.append((features.detach(), grads))
    (reference, reference_grads), (miss, miss_grads), (hit, hit_grads) = results
    assert len(reference_grads) == 2 + 16 * trainable_layers  # projection + the trainable block's tensors
    assert torch.equal(miss, hit) and all(torch.equal(a, b) for a, b in zip(miss_grads, hit_grads))
    torch.testing.assert_close(miss, reference, rtol=1e-4, atol=1e-5)
    for a, b in zip(miss_grads, reference_grads):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)
    assert encoder.frozen_cache.misses == 4 and encoder.frozen_cache.hits == 4


@pytest.mark.parametrize("trainable_layers", [0, 1])
def test_features_do_not_depend_on_batch_mates_or_padding(trainable_layers: int) -> None:
    """What a resumed run relies on: a cold cache gives the same numbers as a warm one filled by other batches."""
    ids, mask = _tokens()
    other_ids, other_mask = _tokens(batch=3, length=31, seed=5)
    # The same four instructions, padded to 31 tokens and in another order, beside other instructions.
    mixed_ids = torch.zeros(7, 31, dtype=torch.long)
    mixed_mask = torch.zeros(7, 31, dtype=torch.long)
    order = [2, 0, 3, 1]
    for slot, i in enumerate(order):
        mixed_ids[slot, :20], mixed_mask[slot, :20] = ids[i], mask[i]
    mixed_ids[4:], mixed_mask[4:] = other_ids, other_mask
    warm = _encoder(trainable_layers).eval()
    with torch.no_grad():
        warm(mixed_ids, mixed_mask)  # fills the cache from another batch
        warm_frozen = warm.frozen_features(ids, mask.bool())
        warm_out, _ = warm(ids, mask)
        cold = _encoder(trainable_layers).eval()
        cold_frozen = cold.frozen_features(ids, mask.bool())
        cold_out, _ = cold(ids, mask)
    assert warm.frozen_cache.hits > 0 and cold.frozen_cache.hits == 4  # cold: its forward hit its own entries
    assert torch.equal(warm_frozen, cold_frozen) and torch.equal(warm_out, cold_out)
    assert not cold_frozen[3, 5:].any()  # zero at padding


def test_frozen_blocks_run_once_per_instruction() -> None:
    encoder = _encoder(1).eval()
    layers = _transformer_layers(encoder.transformer)
    rows_seen = {"frozen": 0, "trainable": 0}

    def count(name: str):
        return lambda module, inputs, output: rows_seen.__setitem__(
            name, rows_seen[name] + inputs[0].shape[0]
        )

    layers[0].register_forward_hook(count("frozen"))
    layers[-1].register_forward_hook(count("trainable"))
    ids, mask = _tokens()
    with torch.no_grad():
        full, _ = encoder(ids, mask)
        part, _ = encoder(ids[1:3], mask[1:3])
    torch.testing.assert_close(part, full[1:3])
    assert rows_seen == {"frozen": 4, "trainable": 4 + 2}  # one row per instruction, once; then cached


def test_empty_instruction_has_zero_frozen_features() -> None:
    encoder = _encoder(0).eval()
    ids, mask = _tokens()
    mask[0] = 0
    with torch.no_grad():
        frozen = encoder.frozen_features(ids, mask.bool())
    assert not frozen[0].any() and frozen[1].any()


def test_changed_frozen_weights_invalidate_the_cache() -> None:
    encoder = _encoder(0).eval()
    ids, mask = _tokens()
    with torch.no_grad():
        before, _ = encoder(ids, mask)
        state = encoder.state_dict()
        key = "transformer.encoder.layer.0.output.dense.bias"
        state[key] = state[key] + 0.5
        encoder.load_state_dict(state)  # copies in place: the version counters move
        after, _ = encoder(ids, mask)
        fresh = _encoder(0).eval()
        fresh.load_state_dict(state)
        expected, _ = fresh(ids, mask)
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
