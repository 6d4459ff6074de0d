"""How good is a validation action error? Compare it with the spread of the demonstrations themselves.

The spread is the error of the best *constant* guess: the training episodes' mean action chunk
(per horizon step: mean position and width, the rotation nearest to the mean rotation), scored on
the validation samples with the same metrics as the policy (``action_errors``: mm and degrees in
the action's own frame, width in mm; the trainer reports it as ``*_spread``). A policy that only
learned "what demonstrations do on average" scores the spread; one that reads its observations
does better.
"""

from __future__ import annotations

import numpy as np

from umi_ops.policy.data import PolicyDataset
from umi_ops.policy.representation import ACTION_DIM_PER_ROBOT, mat_to_rot6d, rot6d_to_mat

__all__ = ["mean_action_chunk"]


def mean_action_chunk(dataset: PolicyDataset, batch_size: int = 4096) -> np.ndarray:
    """The mean action chunk (Ta, action_dim) over every sample of ``dataset`` (no images read)."""
    total: np.ndarray | None = None
    n = 0
    for b in dataset.iter_lowdim(batch_size):
        a = b["action"].astype(np.float64)
        total = a.sum(axis=0) if total is None else total + a.sum(axis=0)
        n += len(a)
    if total is None or n == 0:
        raise ValueError("the dataset has no samples")
    mean = total / n
    # Rotations: the mean 6D vector re-orthonormalized is the rotation nearest to the chordal mean.
    for r in range(mean.shape[-1] // ACTION_DIM_PER_ROBOT):
        s = slice(r * ACTION_DIM_PER_ROBOT + 3, r * ACTION_DIM_PER_ROBOT + 9)
        mean[:, s] = mat_to_rot6d(rot6d_to_mat(mean[:, s]))
    return mean
