"""PNG plots of metrics.json runs (matplotlib, no display needed)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_laps", "plot_compare", "plot_profiles"]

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


def plot_compare(docs: dict, path, title: str = "", bands=("base", "mc")) -> None:
    """Fig. 6-3 style: docs {(framework, seed): metrics document}. The ``bands`` frameworks are
    drawn as mean ± 1 std over seeds; every other framework's runs are overlaid (thin lines) with
    their mean (thick)."""
    frameworks = list(dict.fromkeys(fw for fw, _ in docs))
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    band_colours = {"base": "tab:red", "mc": "tab:blue"}
    colours = [c for c in ("tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                           "tab:cyan", "tab:gray")]
    for ax, (key, label) in zip(axes.ravel(), _PANELS):
        k = 0
        for fw in frameworks:
            runs = [d for (f, _), d in sorted(docs.items()) if f == fw]
            n = min(len(d["iterations"]) for d in runs)
            vals = np.array([[row[key] for row in d["iterations"][:n]] for d in runs])
            laps = np.arange(1, n + 1)
            if fw in bands:
                c = band_colours.get(fw.split()[0], "grey")
                m, s = vals.mean(0), vals.std(0)
                ax.plot(laps, m, color=c, label=f"{fw} (mean ± 1 std)")
                ax.fill_between(laps, m - s, m + s, color=c, alpha=0.2)
            else:
                c = colours[k % len(colours)]
                k += 1
                for v in vals:
                    ax.plot(laps, v, color=c, lw=0.7, alpha=0.6)
                ax.plot(laps, vals.mean(0), color=c, lw=2, label=f"{fw} ({vals.shape[0]} runs)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    for ax in axes[1]:
        ax.set_xlabel("iteration (lap)")
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_profiles(truth, learned: dict, path, title: str = "") -> None:
    """Fig. 2-2 / A-2 style, one panel per anchor: the true along-path range error (mean ± std:
    bias + antenna offset, and the NLOS and LOS noise) against each learned profile's
    b̄(η) ± σ(η). truth: (eta (S,), mean (A, S), std (A, S)); learned: label → BiasProfiles."""
    eta, mean, std = truth
    A = mean.shape[0]
    cols = min(4, A)
    rows = int(np.ceil(A / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), sharex=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for a in range(A):
        ax = axes.ravel()[a]
        ax.fill_between(eta, mean[a] - std[a], mean[a] + std[a], color="k", alpha=0.15, label="truth ± std")
        ax.plot(eta, mean[a], color="k", lw=1.2)
        for k, (name, prof) in enumerate(learned.items()):
            m, v = prof.mean_and_variance(a, eta)
            s = np.sqrt(np.maximum(v, 0.0))
            c = colours[k % len(colours)]
            ax.plot(eta, m, color=c, lw=1.2, label=f"{name} b̄ ± σ")
            ax.plot(eta, m + s, color=c, lw=0.6, ls="--")
            ax.plot(eta, m - s, color=c, lw=0.6, ls="--")
        ax.set_title(f"anchor {a}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[A:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("η (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("range error (m)")
    axes.ravel()[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
