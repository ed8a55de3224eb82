"""The folder LeRobot 0.7's ``envhub`` integration loads ``env.py`` from (see ``envs/lerobot_env.py``)."""
