"""Pictures of deployment runs: joint velocities over an episode (the paper's latency-matching figure)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def joint_velocity_plot(panels: Sequence[tuple[str, FloatArray, FloatArray, FloatArray]], path: str | Path,
                        smooth_s: float = 0.01) -> Path:
    """One panel per ``(title, t (N,) s, qd (N, J) rad/s, qd_max (J,) rad/s)``: every joint's velocity as a
    fraction of its limit, side by side on shared axes; written atomically to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 3.6), sharey=True, squeeze=False)
    for ax, (title, t, qd, qd_max) in zip(axes[0], panels, strict=True):
        frac = qd / np.asarray(qd_max)[None, :]
        if len(t) > 1 and smooth_s > 0:
            k = max(1, round(smooth_s / float(np.median(np.diff(t)))))
            kernel = np.ones(k) / k
            frac = np.stack([np.convolve(frac[:, j], kernel, mode="same") for j in range(frac.shape[1])], axis=1)
        for j in range(frac.shape[1]):
            ax.plot(t, frac[:, j], lw=0.8, label=f"joint {j + 1}")
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.axhline(-1.0, color="k", lw=0.6, ls="--")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("joint velocity / limit")
    axes[0][-1].legend(fontsize=7, loc="upper right", ncol=2)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.part.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def jitter(qd: FloatArray, t: FloatArray, qd_max: FloatArray, floor: float = 0.03, smooth_s: float = 0.05) -> float:
    """Joint direction reversals per second, summed over the joints: how often a joint's velocity (smoothed
    over ``smooth_s``) changes sign while moving faster than ``floor`` of its limit. A smooth motion reverses a
    few times per move; a jittery one (the paper's figure without latency matching) many more."""
    if len(t) < 3:
        return 0.0
    k = max(1, round(smooth_s / float(np.median(np.diff(t)))))
    kernel = np.ones(k) / k
    total = 0
    for j in range(qd.shape[1]):
        v = np.convolve(qd[:, j], kernel, mode="same") / float(qd_max[j])
        moving = v[np.abs(v) > floor]
        total += int(np.count_nonzero(np.diff(np.sign(moving)) != 0))
    return total / float(t[-1] - t[0])
