"""``joint``: one policy trained on every task's data at once (the upper-bound reference row of a table).

Not a continual run: with ``--continual.sampler=joint`` the trainer pools the training frames of every
task in ``--continual.tasks`` (or of every dataset in ``--dataset.repo_id`` + ``--continual.datasets``),
trains ``steps_per_task x n_tasks`` updates on uniform batches of that pool with one warm-up + cosine
schedule (the same total updates as a continual run of the same flags), and evaluates the final policy on
every task. It writes a one-row success matrix (``continual/success_matrix.json``: ``"rows":
["joint (final)"]``) and ``metrics.json`` with ``"joint_reference": true`` and the average success;
NBT, FWT and AUC are not defined for it (there is no sequence) and are reported as such, never faked.

Because it trains one policy over several datasets with identical features, it is also LeRobot's
missing "multi-dataset training" (docs/joint.md). It stores no buffer: the strategy's hook 1 returns
the empty manifest, and the trainer branches on :attr:`ReplayStrategy.trains_jointly`, not on the name.
"""

from __future__ import annotations

from lerobot_anchors.samplers.manifest import BufferManifest
from lerobot_anchors.samplers.strategies.base import Boundary, ReplayStrategy

#: The name of the single pooled "task" the joint run trains (its task folder and checkpoint link).
JOINT_TASK = "joint: all tasks"


class JointTraining(ReplayStrategy):
    name = "joint"
    summary = "joint training on every task's data at once, same total steps (the upper-bound reference)"
    replays = False
    trains_jointly = True

    def build(self, b: Boundary) -> BufferManifest:
        return BufferManifest.empty(
            sampler=self.name, seed=b.seed, task_index=b.task_index, budget=b.budget, n_past=len(b.past)
        )
