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


def plot_sensor_fit(path: Path, kind: str, label: str, r: np.ndarray, z_star: np.ndarray, d: np.ndarray, fit: dict,
                    max_range: float, truncation: float, z_max: float) -> None:
    """The measured residual's histogram against the fitted density: for the beam model the range residual r -
    z_star (m) of the samples against the mixture averaged over their expected ranges; for the endpoint model the
    distance d (m) against the fitted density of d (saturated distances' share said in the title)."""
    from fieldloc.matching.beam import beam_densities
    from fieldloc.matching.learn import endpoint_densities

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    if kind == "beam":
        half = max(1.0, 8 * fit["sigma_hit"])
        edges = np.linspace(-half, half, 121)
        x = 0.5 * (edges[1:] + edges[:-1])
        residual = r - z_star
        counts, _ = np.histogram(residual, edges)
        measured = counts / (len(residual) * (edges[1] - edges[0]))
        star = z_star[np.random.default_rng(0).permutation(len(z_star))[:2000]]
        w = np.array([fit["z_hit"], fit["z_short"], fit["z_max"], fit["z_rand"]])
        p = beam_densities(star[None, :] + x[:, None], np.broadcast_to(star, (len(x), len(star))),
                           fit["sigma_hit"], fit["lambda_short"], max_range) @ w
        fitted = p.mean(axis=1)
        ax.set_xlabel("measured - expected range [m]")
        title = (f"beam model, {label}: {len(r)} beams; z_hit {fit['z_hit']:.3f}, z_short {fit['z_short']:.3f}, "
                 f"z_max {fit['z_max']:.3f}, z_rand {fit['z_rand']:.3f},\nsigma_hit {fit['sigma_hit']:.3f} m, "
                 f"lambda_short {fit['lambda_short']:.3f}/m")
    else:
        edges = np.linspace(0.0, truncation, 76)
        x = 0.5 * (edges[1:] + edges[:-1])
        counts, _ = np.histogram(d[d < truncation], edges)
        measured = counts / (len(d) * (edges[1] - edges[0]))
        fitted = endpoint_densities(x, fit["sigma_hit"], truncation, z_max) @ [fit["z_hit"], fit["z_rand"]]
        saturated = float(np.mean(d >= truncation))
        predicted = float(endpoint_densities(np.array([truncation]), fit["sigma_hit"], truncation, z_max)[0]
                          @ [fit["z_hit"], fit["z_rand"]])
        ax.set_xlabel("endpoint's distance to the map [m]")
        title = (f"endpoint model, {label}: {len(d)} endpoints; z_hit {fit['z_hit']:.3f}, z_rand {fit['z_rand']:.3f}, "
                 f"sigma_hit {fit['sigma_hit']:.3f} m;\nsaturated (>= {truncation:g} m): {saturated:.1%} measured, "
                 f"{predicted:.1%} fitted")
    ax.bar(x, measured, width=edges[1] - edges[0], color="0.75", label="measured")
    ax.plot(x, fitted, color="tab:red", lw=1.5, label="fitted density")
    ax.set_yscale("log")
    ax.set_ylabel("density [1/m]")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", bbox_inches="tight")
    plt.close(fig)
