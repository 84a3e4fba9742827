"""Instruction encoder: a pretrained BERT-family transformer followed by a linear map to the model width.

The frozen part of the transformer (embeddings and every block below the trainable ones) is a fixed function
of the tokens, so its output is computed once per instruction and kept in :class:`FrozenFeatureCache`; each
forward pass then runs only the trainable top blocks and the projection. Training, collection and evaluation
all go through :meth:`InstructionEncoder.forward`, so they share the cache of the encoder they hold.
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict
from collections.abc import Hashable, Iterator, Sequence

import torch
from torch import nn

from habitat_extensions.text import resolve_text_model_path

DEFAULT_CACHE_BYTES = 1 << 30  # 1 GiB: ~9K instructions of 80 tokens at MiniLM's width (384, fp32)


def _transformer_layers(model: nn.Module) -> nn.ModuleList:
    """The ordered list of transformer blocks of a BERT-family model (BERT, RoBERTa, MiniLM, DistilBERT)."""
    for owner_name, list_name in (("encoder", "layer"), ("transformer", "layer")):
        owner = getattr(model, owner_name, None)
        layers = getattr(owner, list_name, None)
        if isinstance(layers, nn.ModuleList):
            return layers
    raise TypeError(f"cannot find the transformer layers of {type(model).__name__}")


def _embedding_module(model: nn.Module) -> nn.Module:
    embeddings = getattr(model, "embeddings", None)
    if not isinstance(embeddings, nn.Module):
        raise TypeError(f"cannot find the embeddings of {type(model).__name__}")
    return embeddings


class _SkipLayer(nn.Module):
    """Stands in for a transformer block that must not run: passes its hidden states through unchanged,
    in the container the real block returns (a tensor in transformers 5, a 1-tuple in transformers 4)."""

    def __init__(self, returns_tuple: bool) -> None:
        super().__init__()
        self.returns_tuple = returns_tuple

    def forward(self, hidden_states: torch.Tensor, *args: object, **kwargs: object) -> object:
        return (hidden_states,) if self.returns_tuple else hidden_states


class FrozenFeatureCache:
    """An LRU map from (encoder identity, numeric context, token row) to one instruction's frozen features
    (M, hidden), bounded in bytes. Hits and misses are counted for the benchmarks."""

    def __init__(self, max_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self.nbytes = 0
        self.hits = 0
        self.misses = 0
        self._entries: OrderedDict[Hashable, torch.Tensor] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: Hashable) -> torch.Tensor | None:
        value = self._entries.get(key)
        if value is None:
            self.misses += 1
            return None
        self._entries.move_to_end(key)
        self.hits += 1
        return value

    def put(self, key: Hashable, value: torch.Tensor) -> None:
        size = value.numel() * value.element_size()
        if size > self.max_bytes:
            return
        old = self._entries.pop(key, None)
        if old is not None:
            self.nbytes -= old.numel() * old.element_size()
        self._entries[key] = value
        self.nbytes += size
        while self.nbytes > self.max_bytes:
            _, evicted = self._entries.popitem(last=False)
            self.nbytes -= evicted.numel() * evicted.element_size()


class InstructionEncoder(nn.Module):
    """Per-token instruction features X = Linear(BERT(w)) (paper Sec. 3.2, "Instruction Encoding").

    Only the last ``trainable_layers`` transformer blocks are fine-tuned (the paper fine-tunes the last one);
    embeddings, earlier blocks and the pooler are frozen and kept in eval mode so their features are
    deterministic. ``trainable_layers=0`` freezes the whole transformer (only the projection trains).
    With ``cache_frozen=True`` the frozen blocks run once per distinct instruction, on its real tokens alone
    (see :meth:`frozen_features`); the result equals the uncached path up to float rounding (the uncached path,
    ``cache_frozen=False``, runs them on the padded batch, whose reductions round differently).

    Shapes:
        token_ids: (B, M) int64; attention_mask: (B, M), 1 / True = real token, 0 = padding.
        returns features (B, M, feature_dim) and the mask as bool (B, M).

    Weights are loaded from local disk only (``habitat_extensions.text.resolve_text_model_path``), which
    raises ``TextModelNotFoundError`` when they are missing.
    """

    def __init__(
        self,
        name_or_path: str,
        feature_dim: int = 128,
        trainable_layers: int = 1,
        cache_frozen: bool = True,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
    ) -> None:
        super().__init__()
        from transformers import AutoModel  # heavy import, only when a text encoder is built

        self.name_or_path = name_or_path
        self.transformer = AutoModel.from_pretrained(
            resolve_text_model_path(name_or_path), local_files_only=True
        )
        layers = _transformer_layers(self.transformer)
        if not 0 <= trainable_layers <= len(layers):
            raise ValueError(f"trainable_layers must be in [0, {len(layers)}], got {trainable_layers}")
        self.transformer.requires_grad_(False)
        self.num_frozen_layers = len(layers) - trainable_layers
        # A plain list (not a ModuleList) so the blocks are not registered twice in the state dict.
        self._trainable_blocks: list[nn.Module] = list(layers[self.num_frozen_layers :])
        for block in self._trainable_blocks:
            block.requires_grad_(True)
        self.trainable_layers = trainable_layers
        self.hidden_size = int(self.transformer.config.hidden_size)
        self.feature_dim = feature_dim
        self.projection = nn.Linear(self.hidden_size, feature_dim)
        self.cache_frozen = cache_frozen
        self.frozen_cache = FrozenFeatureCache(cache_bytes)
        self._layer_returns_tuple = self._probe_layer_output(layers[0])

    def _probe_layer_output(self, layer: nn.Module) -> bool:
        with torch.no_grad():
            out = layer.eval()(torch.zeros(1, 1, self.hidden_size))
        return isinstance(out, tuple)

    def train(self, mode: bool = True) -> InstructionEncoder:
        super().train(mode)
        # Frozen parts stay in eval mode (no dropout): they are a fixed feature extractor.
        self.transformer.eval()
        for block in self._trainable_blocks:
            block.train(mode)
        return self

    def forward(
        self, token_ids: torch.Tensor, attention_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # Ids and mask may come on the host (the training batches keep them there, so that the cache's lookups
        # read no device memory); the features and the mask are on the encoder's device.
        device = self.projection.weight.device
        frozen = self.frozen_features(token_ids, attention_mask) if self.cache_frozen else None
        token_ids = token_ids.to(device, non_blocking=True)
        mask = attention_mask.to(device, non_blocking=True).bool()
        if frozen is None:
            hidden = self.transformer(input_ids=token_ids, attention_mask=mask.long()).last_hidden_state
        elif self.trainable_layers == 0:
            hidden = frozen
        else:
            # The model's own forward builds the attention mask its blocks expect; the embeddings' output is
            # replaced by the cached features and the frozen blocks are skipped.
            with self._skipping(range(self.num_frozen_layers)), self._embeddings_replaced_by(frozen):
                hidden = self.transformer(input_ids=token_ids, attention_mask=mask.long()).last_hidden_state
        return self.projection(hidden), mask

    def frozen_features(self, token_ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The hidden states (B, M, hidden) that enter the first trainable block (the last hidden states when
        nothing trains); zero at padding.

        Each instruction's features are computed alone, on its real tokens only, and cached by those tokens: so
        they are a function of the instruction, not of its batch-mates or the batch's padding length (a resumed
        run, whose first batches meet an empty cache, computes the same numbers as the run it resumes).
        """
        device = self.projection.weight.device
        context = self._cache_context(device)
        # The lookups work on host copies (none is made for host tensors: no device sync in training).
        token_ids, mask = token_ids.cpu(), mask.cpu().bool()
        lengths = mask.sum(dim=1).tolist()
        if not bool(torch.all(mask == (torch.arange(mask.shape[1]) < mask.sum(1, keepdim=True)))):
            raise ValueError("instruction masks must be right-padded (ones, then zeros)")
        rows: list[torch.Tensor | None] = []
        for ids, n in zip(token_ids, lengths):
            if n == 0:  # an empty instruction (all padding) has no features to compute
                rows.append(None)
                continue
            tokens = ids[:n]
            key = (context, tokens.numpy().tobytes())
            row = self.frozen_cache.get(key)
            if row is None:
                tokens = tokens[None].to(device)
                row = self._run_frozen(tokens, torch.ones_like(tokens, dtype=torch.bool))[0]
                self.frozen_cache.put(key, row)
            rows.append(row)
        dtype = next((r.dtype for r in rows if r is not None), self.projection.weight.dtype)
        out = torch.zeros(len(rows), token_ids.shape[1], self.hidden_size, dtype=dtype, device=device)
        for i, row in enumerate(rows):
            if row is not None:
                out[i, : row.shape[0]] = row
        return out

    @torch.no_grad()
    def _run_frozen(self, token_ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        trainable = range(self.num_frozen_layers, self.num_frozen_layers + self.trainable_layers)
        with self._skipping(trainable):
            return self.transformer(input_ids=token_ids, attention_mask=mask.long()).last_hidden_state

    def _cache_context(self, device: torch.device) -> Hashable:
        """What the frozen features depend on besides the tokens: the frozen weights (by storage and version
        counter, so a ``load_state_dict`` or ``.to()`` invalidates), their device, autocast and inference
        mode."""
        device_type = device.type
        autocast = torch.is_autocast_enabled(device_type)
        weights = tuple(
            (p.data_ptr(), p._version, p.dtype) for p in self.transformer.parameters() if not p.requires_grad
        )
        return (
            self.name_or_path,
            self.num_frozen_layers,
            hash(weights),
            str(device),
            autocast and torch.get_autocast_dtype(device_type),
            torch.is_inference_mode_enabled(),
        )

    @contextlib.contextmanager
    def _skipping(self, indices: Sequence[int] | range) -> Iterator[None]:
        layers = _transformer_layers(self.transformer)
        originals = {i: layers[i] for i in indices}
        try:
            for i in originals:
                layers[i] = _SkipLayer(self._layer_returns_tuple)
            yield
        finally:
            for i, layer in originals.items():
                layers[i] = layer

    @contextlib.contextmanager
    def _embeddings_replaced_by(self, hidden: torch.Tensor) -> Iterator[None]:
        handle = _embedding_module(self.transformer).register_forward_hook(lambda *_: hidden)
        try:
            yield
        finally:
            handle.remove()
