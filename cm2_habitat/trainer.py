"""Placeholder CM2 trainer: proves the registration path until the real trainer lands."""

from __future__ import annotations

from habitat_baselines.common.base_trainer import BaseTrainer
from habitat_baselines.common.baseline_registry import baseline_registry


@baseline_registry.register_trainer(name="cm2")
class CM2Trainer(BaseTrainer):
    def __init__(self, config) -> None:
        super().__init__()
        self.config = config

    def train(self) -> None:
        print("cm2 trainer: train (placeholder)")

    def eval(self) -> None:
        print("cm2 trainer: eval (placeholder)")
