"""A picture of a training run: the loss curve, and the validation action errors against the
demonstrations' own spread (:mod:`umi_ops.policy.evaluate`). Matplotlib (Agg); written atomically."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from umi_ops.artifacts import write_with_atomic

__all__ = ["training_picture"]

_ERRORS = (("pos_mm", "position (mm)"), ("rot_deg", "rotation (deg)"), ("width_mm", "width (mm)"))


def training_picture(path: Path, loss_history: Sequence[tuple[int, float]], val_history: Sequence[Mapping[str, float]],
                     spread: Mapping[str, float] | None = None, title: str = "training") -> Path:
    """Left: training loss per step (log scale) and validation loss. Right: validation action errors
    over steps, with the spread of the demonstrations as dashed lines."""
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    if loss_history:
        s, v = np.array(loss_history, dtype=float).T
        ax.plot(s, v, lw=0.8, color="tab:blue", alpha=0.6, label="train loss")
        k = max(1, len(v) // 50)
        if k > 1:
            ax.plot(s[k - 1:], np.convolve(v, np.ones(k) / k, mode="valid"), lw=1.8, color="tab:blue",
                    label=f"train loss (mean of {k})")
    vs = [h for h in val_history if "step" in h]
    if vs and any("val_loss" in h for h in vs):
        ax.plot([h["step"] for h in vs if "val_loss" in h], [h["val_loss"] for h in vs if "val_loss" in h], "o-",
                color="tab:orange", label="validation loss")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("diffusion loss (MSE of the predicted noise or action)")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    colors = ("tab:green", "tab:red", "tab:purple")
    for (key, label), c in zip(_ERRORS, colors, strict=True):
        pts = [(h["step"], h[key]) for h in vs if key in h]
        if pts:
            x, y = np.array(pts, dtype=float).T
            ax2.plot(x, y, "o-", color=c, label=f"validation {label}")
        if spread and key in spread:
            ax2.axhline(spread[key], ls="--", color=c, lw=1, label=f"demonstrations' spread, {label}")
    ax2.set_xlabel("step")
    ax2.set_ylabel("action error over the horizon")
    ax2.set_title("validation action error (EMA policy, DDIM)", fontsize=10)
    if ax2.lines:
        ax2.legend(fontsize=7)
    fig.tight_layout()
    try:
        return write_with_atomic(Path(path), lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    finally:
        plt.close(fig)
