"""Cross-modal attention (paper Sec. 3.3, eq. 1-2), LXMERT style: map tokens query the instruction."""

from __future__ import annotations

import torch
from torch import nn


class MapPositionalEmbedding(nn.Module):
    """Learned 2D positional embedding: a row and a column embedding summed (grids up to ``max_grid``).

    Factorised so one module serves both the 12 x 12 (192 map) and 24 x 24 (384 map) token grids.
    Shapes: tokens (B, h*w, d) row-major -> (B, h*w, d).
    """

    def __init__(self, feature_dim: int, max_grid: int) -> None:
        super().__init__()
        self.rows = nn.Parameter(torch.randn(max_grid, feature_dim) * 0.02)
        self.cols = nn.Parameter(torch.randn(max_grid, feature_dim) * 0.02)

    def forward(self, tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        h, w = grid
        if h > self.rows.shape[0] or w > self.cols.shape[0]:
            raise ValueError(f"token grid {grid} exceeds the positional embedding's {self.rows.shape[0]}")
        position = (self.rows[:h, None, :] + self.cols[None, :w, :]).reshape(h * w, -1)
        return tokens + position


class FeedForward(nn.Sequential):
    def __init__(self, feature_dim: int, hidden_dim: int, dropout: float) -> None:
        super().__init__(
            nn.Linear(feature_dim, hidden_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden_dim, feature_dim),
        )


class CrossModalLayer(nn.Module):
    """One layer of each stack: an instruction (encoder) layer, self-attention + feed-forward, and a map
    (decoder) layer, self-attention, map->instruction cross-attention and feed-forward.

    Every sub-block is residual + post-LayerNorm (as in the transformer / LXMERT). ``ffn_dim`` is the
    feed-forward width (None: 4 x feature_dim).

    Shapes: map_tokens (B, N, d), text_tokens (B, M, d), text_padding (B, M) bool, True = padding.
    :meth:`encode_text` -> text_tokens (B, M, d); :meth:`attend_map` -> (map_tokens (B, N, d), cross-attention
    weights (B, N, M), head-averaged); ``forward`` runs both, the map attending to this layer's text output.
    """

    def __init__(
        self,
        feature_dim: int,
        num_heads: int,
        dropout: float = 0.1,
        ffn_ratio: int = 4,
        ffn_dim: int | None = None,
    ) -> None:
        super().__init__()
        hidden = ffn_dim or ffn_ratio * feature_dim

        def attention() -> nn.MultiheadAttention:
            return nn.MultiheadAttention(feature_dim, num_heads, dropout=dropout, batch_first=True)

        self.text_self_attention, self.text_norm1 = attention(), nn.LayerNorm(feature_dim)
        self.text_feed_forward, self.text_norm2 = (
            FeedForward(feature_dim, hidden, dropout),
            nn.LayerNorm(feature_dim),
        )
        self.map_self_attention, self.map_norm1 = attention(), nn.LayerNorm(feature_dim)
        self.cross_attention, self.map_norm2 = attention(), nn.LayerNorm(feature_dim)
        self.map_feed_forward, self.map_norm3 = (
            FeedForward(feature_dim, hidden, dropout),
            nn.LayerNorm(feature_dim),
        )
        self.dropout = nn.Dropout(dropout)

    def forward(
        self, map_tokens: torch.Tensor, text_tokens: torch.Tensor, text_padding: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        text_tokens = self.encode_text(text_tokens, text_padding)
        map_tokens, weights = self.attend_map(map_tokens, text_tokens, text_padding)
        return map_tokens, text_tokens, weights

    def encode_text(self, text_tokens: torch.Tensor, text_padding: torch.Tensor) -> torch.Tensor:
        attended, _ = self.text_self_attention(
            text_tokens, text_tokens, text_tokens, key_padding_mask=text_padding, need_weights=False
        )
        text_tokens = self.text_norm1(text_tokens + self.dropout(attended))
        return self.text_norm2(text_tokens + self.dropout(self.text_feed_forward(text_tokens)))

    def attend_map(
        self, map_tokens: torch.Tensor, text_tokens: torch.Tensor, text_padding: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        attended, _ = self.map_self_attention(map_tokens, map_tokens, map_tokens, need_weights=False)
        map_tokens = self.map_norm1(map_tokens + self.dropout(attended))
        # Eq. 1-2: Q from the map, K and V from the instruction; padded words are masked out as keys.
        attended, weights = self.cross_attention(
            map_tokens, text_tokens, text_tokens, key_padding_mask=text_padding, need_weights=True
        )
        map_tokens = self.map_norm2(map_tokens + self.dropout(attended))
        map_tokens = self.map_norm3(map_tokens + self.dropout(self.map_feed_forward(map_tokens)))
        return map_tokens, weights


class CrossModalAttention(nn.Module):
    """H = CrossModalAttention(Y, X): instruction-attended map features, ``depth`` stacked layers.

    Encoder-decoder order (the transformer's): the instruction runs through all ``depth`` encoder layers first,
    and every map (decoder) layer's cross-attention reads the last encoder layer's output. With depth 1 this is
    the same as one layer's ``forward``.

    Shapes:
        map_tokens: (B, N, d) from a :class:`MapEncoder`, row-major over ``grid`` = (h, w), N = h * w.
        text_features: (B, M, d); text_mask: (B, M), 1 / True = real token.
        returns H (B, N, d) and the last layer's cross-attention weights (B, N, M), averaged over heads; each
        row sums to 1 over the real tokens and is exactly 0 on padding.
    """

    def __init__(
        self,
        feature_dim: int = 128,
        num_heads: int = 4,
        depth: int = 1,
        max_grid: int = 24,
        dropout: float = 0.1,
        ffn_dim: int | None = None,
    ) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.positional_embedding = MapPositionalEmbedding(feature_dim, max_grid)
        self.layers = nn.ModuleList(
            CrossModalLayer(feature_dim, num_heads, dropout, ffn_dim=ffn_dim) for _ in range(depth)
        )

    def forward(
        self,
        map_tokens: torch.Tensor,
        grid: tuple[int, int],
        text_features: torch.Tensor,
        text_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        text_padding = ~text_mask.bool()
        map_tokens = self.positional_embedding(map_tokens, grid)
        for layer in self.layers:
            text_features = layer.encode_text(text_features, text_padding)
        weights = map_tokens.new_zeros(())
        for layer in self.layers:
            map_tokens, weights = layer.attend_map(map_tokens, text_features, text_padding)
        return map_tokens, weights
