"""``lerobot-continual-train``: the continual trainer as its own console script.

Works as ``lerobot-continual-train ...``, ``accelerate launch $(which lerobot-continual-train) ...`` and
``torchrun --nproc_per_node=N $(which lerobot-continual-train) ...``; takes the same flags as
``lerobot-train --continual.*``.
"""


def main() -> None:
    from lerobot_anchors.exits import take_debug_flag

    take_debug_flag()
    # Importing these registers the ``--policy.type`` / ``--env.type`` choices, which a script that is
    # not ``lerobot-train`` itself would otherwise lack.
    import lerobot.envs  # noqa: F401
    import lerobot.policies  # noqa: F401
    import lerobot.rewards  # noqa: F401
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    from lerobot_anchors.plugin import register_envs

    register_envs()  # in case the plugin distribution is not installed (e.g. run from a checkout)
    from lerobot_anchors.train.entry import continual_train

    continual_train()


if __name__ == "__main__":
    main()
