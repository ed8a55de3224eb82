"""The draccus-parsed entry point shared by ``lerobot-train --continual.*`` and ``lerobot-continual-train``.

No ``from __future__ import annotations``: ``parser.wrap()`` needs the real class object.
"""

import sys

from lerobot.configs import parser

from lerobot_anchors.config import ContinualConfigError
from lerobot_anchors.train.pipeline_config import ContinualTrainPipelineConfig


@parser.wrap()
def continual_train(cfg: ContinualTrainPipelineConfig, accelerator=None):
    from lerobot_anchors.train.loop import run_continual

    try:
        return run_continual(cfg, accelerator=accelerator)
    except ContinualConfigError as e:
        # A bad flag is the user's to fix: say which, without a traceback.
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
