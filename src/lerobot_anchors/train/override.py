"""Route ``lerobot-train`` to the continual trainer, but only when the user asks for it.

LeRobot's ``lerobot-train`` parses exactly ``TrainPipelineConfig``, which rejects ``--continual.*``.
When the plugin is imported (``register_third_party_plugins()`` runs in ``main()`` *before*
``train()``), we swap the module-global ``train`` of the already-running ``lerobot_train`` module for
our entry point, whose config class adds the ``continual`` group.

We only swap when a ``--continual`` flag is present (or a ``--config_path`` JSON carries a
``continual`` key, i.e. a continual run is being resumed, or help is requested so that ``--help`` lists
the flags). A plain ``lerobot-train`` run therefore stays byte-for-byte stock: its
``train_config.json`` gains no ``continual`` key and stock LeRobot can still resume it.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

logger = logging.getLogger(__name__)

_TRAIN_MODULE = "lerobot.scripts.lerobot_train"


def _config_path_has_continual(argv: list[str]) -> bool:
    for i, tok in enumerate(argv):
        value = None
        if tok.startswith("--config_path="):
            value = tok.split("=", 1)[1]
        elif tok == "--config_path" and i + 1 < len(argv):
            value = argv[i + 1]
        if value:
            path = Path(value)
            if path.is_dir():
                path = path / "train_config.json"
            try:
                return "continual" in json.loads(path.read_text())
            except (OSError, ValueError):
                return False
    return False


def wants_continual(argv: list[str] | None = None) -> bool:
    """True when this ``lerobot-train`` invocation is a continual run (or asks for help)."""
    argv = sys.argv[1:] if argv is None else argv
    if any(a == "--continual" or a.startswith(("--continual.", "--continual=")) for a in argv):
        return True
    if any(a in ("-h", "--help") for a in argv):
        return True
    return _config_path_has_continual(argv)


def _running_train_modules() -> list:
    targets = []
    mod = sys.modules.get(_TRAIN_MODULE)
    if mod is not None:
        targets.append(mod)
    main = sys.modules.get("__main__")
    # ``python -m lerobot.scripts.lerobot_train`` / ``accelerate launch -m`` / ``torchrun -m``
    if main is not None and getattr(getattr(main, "__spec__", None), "name", None) == _TRAIN_MODULE:
        targets.append(main)
    return targets


def install_train_override(argv: list[str] | None = None) -> bool:
    """Swap ``lerobot_train.train`` for the continual entry point. Returns True if swapped."""
    targets = _running_train_modules()
    if not targets or not wants_continual(argv):
        return False
    from lerobot_anchors.exits import take_debug_flag
    from lerobot_anchors.train.entry import continual_train

    take_debug_flag()
    for module in targets:
        if getattr(module, "train", None) is not continual_train:
            module.train = continual_train
    logger.debug("lerobot-train routed to lerobot_anchors' continual trainer")
    return True
