"""Figure 8 of the paper: a real (tracked) against a synthesised trajectory of AAM parameters."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def plot_trajectories(path, real, synth, *, fps=25.0, names=None, phones=None, title=""):
    """Write a PNG with one panel per parameter: tracked (solid) and synthesised (dashed).

    Parameters
    ----------
    path : path
        PNG to write (atomically).
    real, synth : np.ndarray [shape=(T, n)]
        The parameters to compare (e.g. the first 3 shape parameters), at ``fps``.
    names : list of str, optional
        Panel labels.
    phones : dict, optional
        A PhoneTrack drawn as labelled bands along the top panel.
    """
    import matplotlib  # deferred: heavy (CONTRIBUTING.md, "Imports")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: heavy (CONTRIBUTING.md, "Imports")
    real, synth = np.atleast_2d(real), np.atleast_2d(synth)
    T = min(len(real), len(synth))
    n = real.shape[1]
    t = np.arange(T) / fps
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.0 * n + 0.6), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        ax.plot(t, real[:T, i], "k-", lw=1.4, label="tracked")
        ax.plot(t, synth[:T, i], "r--", lw=1.4, label="synthesised")
        r = np.corrcoef(real[:T, i], synth[:T, i])[0, 1] if T > 2 else np.nan
        ax.set_ylabel((names[i] if names else f"p{i + 1}") + f"\nr={r:.2f}")
        ax.grid(alpha=0.3)
    if phones:
        ax = axes[0, 0]
        lo, hi = ax.get_ylim()
        for p, a, b in zip(phones["phone"], phones["start_s"], phones["end_s"]):
            if p not in ("SIL", "SP"):
                ax.axvline(a, color="0.8", lw=0.5)
                ax.text(0.5 * (a + b), hi, p, ha="center", va="bottom", fontsize=6)
    axes[0, 0].legend(loc="lower right", fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return str(path)
