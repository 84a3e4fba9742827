"""Language-informed two-stage semantic map predictor (paper Sec. 3.4)."""

from __future__ import annotations

import torch
from torch import nn

from habitat_extensions.conventions import DEFAULT_MAP, NUM_OCCUPANCY_CLASSES
from habitat_extensions.semantics import NUM_CM2_CLASSES

from .attention import CrossModalAttention
from .map_encoder import MAP_ENCODER_STRIDE, MapEncoder
from .resnet_unet import ResNetUNet
from .unet import UNet

# The plain UNets' widths (cpu_small preset): each 192 x 192 UNet at ~20 ms on one CPU core.
DEFAULT_MAP_UNET_WIDTHS: tuple[int, ...] = (8, 16, 32, 64)
# The ResNet18 UNets' decoder (the authors' public code): 256 / 256 / 128 / 64 channels.
RESNET_MAP_DECODER_WIDTHS: tuple[int, ...] = (256, 256, 128, 64)
UNET_KINDS = ("plain", "resnet18")


class MapPredictor(nn.Module):
    """o_hat = g^o(o_t, H^o), s_hat = g^s(softmax(o_hat), H^o, chi_hat) with H^o = Attn(Enc(o_t), X).

    H^o (the instruction-attended occupancy tokens, a 12 x 12 grid for 192 maps) is reshaped to (d, 12, 12)
    and concatenated at the bottleneck of both UNets. ``use_map_attention=False`` is the paper's
    CM2-w/o-MapAttn ablation: no map encoder, no attention, no instruction input; the UNets are plain.
    ``unet`` picks g^o and g^s: "plain" (:class:`UNet` of ``unet_widths``) or "resnet18" (:class:`ResNetUNet`,
    ImageNet-initialised from ``imagenet_weights`` when given, like the map encoder).

    Shapes:
        occupancy_input: (B, 3, H, W) per-class probabilities / one-hot of the ground-projected depth o_t.
        semantic_projection: (B, 27, H, W) ground-projected RGB segmentation chi_hat_t.
        text_features: (B, M, d), text_mask: (B, M) (only with map attention).
        returns {"occupancy_logits": (B, 3, H, W), "semantic_logits": (B, 27, H, W)} and, with map attention,
        "map_attention": (B, N, M) cross-attention weights (N = H/16 * W/16).
    """

    def __init__(
        self,
        feature_dim: int = 128,
        num_heads: int = 4,
        attention_depth: int = 1,
        map_size: int = DEFAULT_MAP.size,
        unet_widths: tuple[int, ...] = DEFAULT_MAP_UNET_WIDTHS,
        use_map_attention: bool = True,
        imagenet_weights: str | None = None,
        dropout: float = 0.1,
        unet: str = "plain",
        attention_ffn_dim: int | None = None,
        map_encoder_truncation: str = "layer3",
    ) -> None:
        super().__init__()
        if unet not in UNET_KINDS:
            raise ValueError(f"map predictor unet must be one of {UNET_KINDS}, got {unet!r}")
        self.use_map_attention = use_map_attention
        bottleneck_channels = feature_dim if use_map_attention else 0
        if use_map_attention:
            self.occupancy_encoder = MapEncoder(
                NUM_OCCUPANCY_CLASSES, feature_dim, imagenet_weights, map_encoder_truncation
            )
            self.attention = CrossModalAttention(
                feature_dim,
                num_heads,
                attention_depth,
                max_grid=map_size // MAP_ENCODER_STRIDE,
                dropout=dropout,
                ffn_dim=attention_ffn_dim,
            )
        semantic_in = NUM_OCCUPANCY_CLASSES + NUM_CM2_CLASSES
        if unet == "plain":
            self.occupancy_unet = UNet(
                NUM_OCCUPANCY_CLASSES, NUM_OCCUPANCY_CLASSES, unet_widths, bottleneck_channels
            )
            self.semantic_unet = UNet(semantic_in, NUM_CM2_CLASSES, unet_widths, bottleneck_channels)
        else:
            self.occupancy_unet = ResNetUNet(
                NUM_OCCUPANCY_CLASSES,
                NUM_OCCUPANCY_CLASSES,
                decoder_widths=RESNET_MAP_DECODER_WIDTHS,
                bottleneck_channels=bottleneck_channels,
                imagenet_weights=imagenet_weights,
            )
            self.semantic_unet = ResNetUNet(
                semantic_in,
                NUM_CM2_CLASSES,
                decoder_widths=RESNET_MAP_DECODER_WIDTHS,
                bottleneck_channels=bottleneck_channels,
                imagenet_weights=imagenet_weights,
            )

    def forward(
        self,
        occupancy_input: torch.Tensor,
        semantic_projection: torch.Tensor,
        text_features: torch.Tensor | None = None,
        text_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        outputs: dict[str, torch.Tensor] = {}
        attended_grid = None
        if self.use_map_attention:
            if text_features is None or text_mask is None:
                raise ValueError("the map predictor with map attention needs text_features and text_mask")
            tokens, grid = self.occupancy_encoder(occupancy_input)
            attended, outputs["map_attention"] = self.attention(tokens, grid, text_features, text_mask)
            attended_grid = attended.transpose(1, 2).reshape(attended.shape[0], -1, *grid)
        occupancy_logits = self.occupancy_unet(occupancy_input, attended_grid)
        # The second stage sees the first stage's class probabilities, so one backward pass trains both.
        semantic_input = torch.cat([occupancy_logits.softmax(dim=1), semantic_projection], dim=1)
        outputs["occupancy_logits"] = occupancy_logits
        outputs["semantic_logits"] = self.semantic_unet(semantic_input, attended_grid)
        return outputs
