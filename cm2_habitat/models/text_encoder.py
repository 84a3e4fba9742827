"""Instruction encoder: a pretrained BERT-family transformer followed by a linear map to the model width."""

from __future__ import annotations

import torch
from torch import nn

from habitat_extensions.text import resolve_text_model_path


def _transformer_layers(model: nn.Module) -> nn.ModuleList:
    """The ordered list of transformer blocks of a BERT-family model (BERT, RoBERTa, MiniLM, DistilBERT)."""
    for owner_name, list_name in (("encoder", "layer"), ("transformer", "layer")):
        owner = getattr(model, owner_name, None)
        layers = getattr(owner, list_name, None)
        if isinstance(layers, nn.ModuleList):
            return layers
    raise TypeError(f"cannot find the transformer layers of {type(model).__name__}")


class InstructionEncoder(nn.Module):
    """Per-token instruction features X = Linear(BERT(w)) (paper Sec. 3.2, "Instruction Encoding").

    Only the last ``trainable_layers`` transformer blocks are fine-tuned (the paper fine-tunes the last one);
    embeddings, earlier blocks and the pooler are frozen and kept in eval mode so their features are
    deterministic. ``trainable_layers=0`` freezes the whole transformer (only the projection trains).

    Shapes:
        token_ids: (B, M) int64; attention_mask: (B, M), 1 / True = real token, 0 = padding.
        returns features (B, M, feature_dim) and the mask as bool (B, M).

    Weights are loaded from local disk only (``habitat_extensions.text.resolve_text_model_path``), which
    raises ``TextModelNotFoundError`` when they are missing.
    """

    def __init__(self, name_or_path: str, feature_dim: int = 128, trainable_layers: int = 1) -> None:
        super().__init__()
        from transformers import AutoModel  # heavy import, only when a text encoder is built

        self.transformer = AutoModel.from_pretrained(
            resolve_text_model_path(name_or_path), local_files_only=True
        )
        layers = _transformer_layers(self.transformer)
        if not 0 <= trainable_layers <= len(layers):
            raise ValueError(f"trainable_layers must be in [0, {len(layers)}], got {trainable_layers}")
        self.transformer.requires_grad_(False)
        # A plain list (not a ModuleList) so the blocks are not registered twice in the state dict.
        self._trainable_blocks: list[nn.Module] = list(layers[len(layers) - trainable_layers :])
        for block in self._trainable_blocks:
            block.requires_grad_(True)
        self.trainable_layers = trainable_layers
        self.hidden_size = int(self.transformer.config.hidden_size)
        self.feature_dim = feature_dim
        self.projection = nn.Linear(self.hidden_size, feature_dim)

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
        mask = attention_mask.bool()
        hidden = self.transformer(input_ids=token_ids, attention_mask=mask.long()).last_hidden_state
        return self.projection(hidden), mask
