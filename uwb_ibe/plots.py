"""PNG plots of metrics.json runs (matplotlib, no display needed)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_laps"]

_PANELS = (("mae_p", "MAE p (m)"), ("mae_v", "MAE v (m/s)"), ("mae_xi", "MAE ξ (m)"), ("mae_xi_dot", "MAE ξ̇ (m/s)"))


def plot_laps(runs: dict, path, title: str = "") -> None:
    """runs: label → list of metrics documents (one per seed). Draws the four MAEs over laps,
    the mean of each label's seeds as a line with a ±1 std band."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    for ax, (key, label) in zip(axes.ravel(), _PANELS):
        for name, docs in runs.items():
            n = min(len(d["iterations"]) for d in docs)
            vals = np.array([[row[key] for row in d["iterations"][:n]] for d in docs])
            laps = np.arange(1, n + 1)
            mean = vals.mean(0)
            line, = ax.plot(laps, mean, label=name)
            if vals.shape[0] > 1:
                std = vals.std(0)
                ax.fill_between(laps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    for ax in axes[1]:
        ax.set_xlabel("iteration (lap)")
    axes[0, 0].legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
