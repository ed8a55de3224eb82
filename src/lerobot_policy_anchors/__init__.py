"""Plugin entry point that LeRobot imports by distribution name.

LeRobot's ``register_third_party_plugins()`` imports every installed distribution whose name starts
with ``lerobot_policy_`` (and a few other prefixes) *as a module of the same name*. This shim is that
module; all real code lives in :mod:`lerobot_anchors`.
"""

from lerobot_anchors.plugin import register

register()
