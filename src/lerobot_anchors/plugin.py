"""How LeRobot finds us: env registration and the ``lerobot-train --continual.*`` override."""

from __future__ import annotations

import importlib
import logging

logger = logging.getLogger(__name__)

# Modules whose import registers ``@EnvConfig.register_subclass(...)`` types. They import no simulator
# (MuJoCo, gymnasium-robotics, MetaWorld are the optional extras ``[fetch]``/``[metaworld]``, imported
# when an env is built), so registering costs only the dataclass definitions and works without the extras:
# using a type without its extra fails while parsing, with the install command (``envs/extras.py``).
ENV_MODULES = ("lerobot_anchors.envs.fetch_goals", "lerobot_anchors.envs.metaworld_pairs")


def register_envs() -> None:
    for name in ENV_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as e:  # pragma: no cover - only while a suite is absent
            if e.name != name:
                raise


def register() -> None:
    """Called when LeRobot imports the plugin (``register_third_party_plugins``)."""
    register_envs()
    from lerobot_anchors.train.override import install_train_override

    install_train_override()
