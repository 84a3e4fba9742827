"""CM2 networks (tensor level), losses, training targets and metrics."""

from .attention import CrossModalAttention, CrossModalLayer, MapPositionalEmbedding
from .cm2 import CM2, MODEL_PRESETS, CM2ModelConfig
from .losses import CM2Loss, CM2LossConfig
from .map_encoder import MAP_ENCODER_STRIDE, MapEncoder
from .map_predictor import MapPredictor
from .metrics import (
    ConfusionMatrix,
    DecodedWaypoints,
    GoalConfidenceMeter,
    PCWMeter,
    decode_waypoints,
    waypoints_correct,
)
from .resnet_unet import ResNetUNet, TraversedHead
from .segmentation import RGBSegmentationUNet
from .text_encoder import InstructionEncoder
from .unet import ConvBlock, UNet
from .waypoint_predictor import WaypointPredictor

__all__ = [
    "CM2",
    "MAP_ENCODER_STRIDE",
    "MODEL_PRESETS",
    "CM2Loss",
    "CM2LossConfig",
    "CM2ModelConfig",
    "ConfusionMatrix",
    "ConvBlock",
    "CrossModalAttention",
    "CrossModalLayer",
    "DecodedWaypoints",
    "GoalConfidenceMeter",
    "InstructionEncoder",
    "MapEncoder",
    "MapPositionalEmbedding",
    "MapPredictor",
    "PCWMeter",
    "RGBSegmentationUNet",
    "ResNetUNet",
    "TraversedHead",
    "UNet",
    "WaypointPredictor",
    "decode_waypoints",
    "waypoints_correct",
]
