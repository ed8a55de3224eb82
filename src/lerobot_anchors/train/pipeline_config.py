"""``TrainPipelineConfig`` + the ``continual`` group: the config class of a continual run.

No ``from __future__ import annotations`` here: LeRobot's ``parser.wrap()`` reads the *runtime*
annotation of the entry point's first parameter to decide which class to parse.
"""

from dataclasses import dataclass, field

from lerobot.configs.train import TrainPipelineConfig

from lerobot_anchors.config import ContinualConfig


@dataclass
class ContinualTrainPipelineConfig(TrainPipelineConfig):
    continual: ContinualConfig = field(default_factory=ContinualConfig)
