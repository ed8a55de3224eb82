"""How LeRobot finds us: env registration and the ``lerobot-train --continual.*`` override."""

from __future__ import annotations

import logging

from lerobot_anchors.envs.common import BUILTIN_SUITES

logger = logging.getLogger(__name__)

# The suites' modules come from the one suite table (``envs/common.py``: the built-ins and the
# ``lerobot_anchors.suites`` entry points). Importing one registers ``@EnvConfig.register_subclass(...)``
# types; they import no simulator (MuJoCo, gymnasium-robotics, MetaWorld are the optional extras
# ``[fetch]``/``[metaworld]``, imported when an env is built), so registering costs only the dataclass
# definitions and works without the extras: using a type without its extra fails while parsing, with the
# install command (``envs/extras.py``). This tuple is the built-in part, kept for callers of the old name.
ENV_MODULES = tuple(spec.module for spec in BUILTIN_SUITES.values())


def register_envs() -> None:
    """Register every suite of the table with LeRobot's env registry (and ours): built-ins and the suites
    other packages declare in the ``lerobot_anchors.suites`` entry-point group. A third-party suite that
    fails to import is logged, never raised: it must not break every LeRobot command."""
    from lerobot_anchors.envs.common import import_suite_modules

    import_suite_modules()


def register() -> None:
    """Called when LeRobot imports the plugin (``register_third_party_plugins``)."""
    register_envs()
    from lerobot_anchors.train.override import install_train_override

    install_train_override()
