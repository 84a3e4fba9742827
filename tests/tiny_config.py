"""Overrides that shrink CM2 to a model the CPU trains in seconds (shared by the trainer, policy and e2e tests)."""

TINY_MODEL = [
    "cm2.model.preset=cpu_small",
    "cm2.model.map_size=64",
    "cm2.model.feature_dim=16",
    "cm2.model.num_heads=2",
    "cm2.model.map_unet_widths=[4,8,8,16]",
    "cm2.model.waypoint_unet_widths=[8,8,16,16]",
    "cm2.model.trainable_bert_layers=0",
]
