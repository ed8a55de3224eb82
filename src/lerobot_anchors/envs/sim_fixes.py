"""Fixes for the simulators under the MuJoCo releases that broke them (used by ``envs/`` and
``eval/rollout.py``).

Each fix is gated on *detecting* the change it absorbs (calling the stock helper, reading the size MuJoCo
reports), not on a version string, so it is a no-op wherever the stock code works. docs/suites.md lists
which MuJoCo versions need which (measured with ``benchmarks/measure_mujoco_range.py``):

* gymnasium-robotics 1.4.x's joint helpers under MuJoCo >= 3.12 (:func:`fetch_mujoco_utils`);
* MetaWorld 3.0.0's ``reset_mocap_welds`` under MuJoCo >= 3.17 (:func:`patch_metaworld_mocap_welds`).

They sit beside the envs rather than in ``lerobot_anchors.compat`` because they concern the simulators,
not LeRobot: ``compat`` absorbs LeRobot version differences only (where LeRobot keeps
``metaworld_config.json`` and how its ``make_env`` builds a plugin env stay there). MuJoCo,
gymnasium-robotics and MetaWorld are imported inside the functions, so importing this module is free.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

logger = logging.getLogger(__name__)


@functools.cache
def gymnasium_robotics_joint_helpers_broken() -> bool:
    """Whether gymnasium-robotics' ``mujoco_utils.get_joint_qpos`` fails on a plain slide joint here.

    Its helpers test ``model.jnt_type[j] in (mjtJoint.mjJNT_HINGE, mjtJoint.mjJNT_SLIDE)``; from MuJoCo 3.12
    on that membership test is False for the int32 the model stores, so every stock Fetch env dies at
    construction with a bare ``AssertionError``. Detected by calling the stock helper on a one-joint model.
    """
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint name="s" type="slide"/><geom size="0.1"/></body></worldbody></mujoco>'
    )
    try:
        mujoco_utils.get_joint_qpos(model, mujoco.MjData(model), "s")
    except AssertionError:
        return True
    return False


def _patched_mujoco_utils() -> Any:
    """gymnasium-robotics' ``mujoco_utils`` with the four joint helpers comparing plain ints.

    A namespace, not a patch of gymnasium-robotics: only the envs that ask for it (``fetch_sim``) use it.
    The replacements read and write the same qpos/qvel slices as the stock helpers on older MuJoCo.
    """
    from types import SimpleNamespace

    import mujoco
    import numpy as np
    from gymnasium_robotics.utils import mujoco_utils

    free, ball = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)
    nq_of = {free: 7, ball: 4}
    nv_of = {free: 6, ball: 3}
    joint_obj = mujoco.mjtObj.mjOBJ_JOINT

    def joint(model: Any, name: str) -> int:
        joint_id = mujoco.mj_name2id(model, joint_obj, name)
        if joint_id == -1:
            raise KeyError(f"Joint {name!r} is not part of the model.")
        return joint_id

    def get_joint_qpos(model: Any, data: Any, name: str) -> Any:
        j = joint(model, name)
        a = model.jnt_qposadr[j]
        return data.qpos[a : a + nq_of.get(int(model.jnt_type[j]), 1)].copy()

    def get_joint_qvel(model: Any, data: Any, name: str) -> Any:
        j = joint(model, name)
        a = model.jnt_dofadr[j]
        return data.qvel[a : a + nv_of.get(int(model.jnt_type[j]), 1)].copy()

    def set_joint_qpos(model: Any, data: Any, name: str, value: Any) -> None:
        j = joint(model, name)
        a = model.jnt_qposadr[j]
        n = nq_of.get(int(model.jnt_type[j]), 1)
        data.qpos[a : a + n] = np.asarray(value, dtype=np.float64).reshape(n)

    def robot_get_obs(model: Any, data: Any, joint_names: Any) -> tuple[Any, Any]:
        names = [n for n in joint_names if n.startswith("robot")]
        if data.qpos is None or not names:
            return np.zeros(0), np.zeros(0)
        return (
            np.squeeze(np.array([get_joint_qpos(model, data, n) for n in names])),
            np.squeeze(np.array([get_joint_qvel(model, data, n) for n in names])),
        )

    utils = SimpleNamespace(
        **{k: getattr(mujoco_utils, k) for k in dir(mujoco_utils) if not k.startswith("__")}
    )
    utils.get_joint_qpos = get_joint_qpos
    utils.get_joint_qvel = get_joint_qvel
    utils.set_joint_qpos = set_joint_qpos
    utils.robot_get_obs = robot_get_obs
    return utils


@functools.cache
def fetch_mujoco_utils() -> Any:
    """The ``mujoco_utils`` the Fetch envs should use: stock where it works, the int-comparing copy otherwise.

    Drop once gymnasium-robotics ships helpers that work under MuJoCo >= 3.12 and that is the minimum.
    """
    if gymnasium_robotics_joint_helpers_broken():
        logger.debug(
            "gymnasium-robotics joint helpers fail under this MuJoCo: using the int-comparing copies"
        )
        return _patched_mujoco_utils()
    from gymnasium_robotics.utils import mujoco_utils

    return mujoco_utils


#: MetaWorld 3.0.0's ``reset_mocap_welds`` writes this literal 11-value weld into ``eq_data``.
_METAWORLD_WELD = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)


def metaworld_weld_fix_needed() -> bool:
    """Whether MetaWorld's 11-value weld no longer fits a row of ``eq_data`` (``mjNEQDATA``; 12 from MuJoCo
    3.17 on), which makes every MetaWorld env constructor raise ``could not broadcast (11,) into (12,)``."""
    import mujoco

    return int(mujoco.mjNEQDATA) != len(_METAWORLD_WELD)


def patch_metaworld_mocap_welds() -> bool:
    """Replace ``SawyerMocapBase.reset_mocap_welds`` where :func:`metaworld_weld_fix_needed`; True if patched.

    The replacement writes the same 11 values and zeroes the rest of the row (the new trailing flag would
    make ``mj_setConst`` recompute the relative pose), i.e. MetaWorld's own weld. Idempotent.
    """
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    if getattr(SawyerMocapBase.reset_mocap_welds, "_anchors_patched", False):
        return True
    if not metaworld_weld_fix_needed():
        return False
    import mujoco
    import numpy as np

    weld = np.array(_METAWORLD_WELD)

    def reset_mocap_welds(self: Any) -> None:
        if self.model.nmocap > 0 and self.model.eq_data is not None:
            for i in range(self.model.eq_data.shape[0]):
                if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                    self.model.eq_data[i] = 0.0
                    self.model.eq_data[i][: weld.size] = weld
        mujoco.mj_forward(self.model, self.data)

    reset_mocap_welds._anchors_patched = True  # type: ignore[attr-defined]
    SawyerMocapBase.reset_mocap_welds = reset_mocap_welds
    logger.debug("patched MetaWorld reset_mocap_welds for mjNEQDATA=%d", mujoco.mjNEQDATA)
    return True
