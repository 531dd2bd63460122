"""PNG plots (matplotlib, no display needed)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fieldloc.matching.atomic import atomic_write  # noqa: E402


def plot_landmark_run(path: Path, truth: np.ndarray, dead_reckoning: np.ndarray, fused: np.ndarray,
                      landmarks: np.ndarray, labels: tuple[str, ...], title: str) -> None:
    """Top view: ground truth, dead reckoning and fused (x, y) tracks (N, 2+) with the landmarks (K, 2+)."""
    fig, ax = plt.subplots(figsize=(9, 6), dpi=120)
    ax.plot(truth[:, 0], truth[:, 1], color="0.3", lw=1.0, label="ground truth")
    ax.plot(dead_reckoning[:, 0], dead_reckoning[:, 1], color="tab:orange", lw=0.8, label="dead reckoning")
    ax.plot(fused[:, 0], fused[:, 1], color="tab:blue", lw=0.8, label="fused")
    ax.scatter(landmarks[:, 0], landmarks[:, 1], marker="^", color="tab:red", zorder=3, label="landmarks")
    for (x, y), name in zip(landmarks[:, :2], labels):
        ax.annotate(name, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", bbox_inches="tight")
    plt.close(fig)
