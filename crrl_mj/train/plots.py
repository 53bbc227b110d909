"""Training-curve plot: V1 vs V2 episode reward (50-episode moving average), recoveries per
episode and recovery success rate (the paper's training figure)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def moving_average(values: Sequence[float], window: int = 50) -> np.ndarray:
    """Trailing mean over up to ``window`` values (the first points average what exists)."""
    x = np.asarray(values, dtype=float)
    if len(x) == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_training_curve(episodes: list[dict[str, Any]], path: str | Path, *, window: int = 50,
                        title: str = "CRRL causal training") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.arange(1, len(episodes) + 1)
    get = lambda key: [float(e.get(key, 0.0)) for e in episodes]  # noqa: E731
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    ax = axes[0]
    for v, label, colour in (("v1", "V1 frozen pretrained", "tab:blue"), ("v2", "V2 causal training", "tab:red")):
        raw = get(f"reward_{v}")
        ax.plot(n, raw, color=colour, alpha=0.2, lw=0.8)
        ax.plot(n, moving_average(raw, window), color=colour, lw=2, label=f"{label} ({window}-ep MA)")
    ax.set_xlabel("episode")
    ax.set_ylabel("episode reward")
    ax.legend()
    ax.set_title("episode reward")
    ax = axes[1]
    rec = get("recoveries_v2")
    ax.bar(n, rec, color="tab:orange", alpha=0.4, width=1.0)
    ax.plot(n, moving_average(rec, window), color="tab:orange", lw=2)
    ax.set_xlabel("episode")
    ax.set_ylabel("recoveries per episode (V2)")
    ax.set_title("recovery utilisation")
    ax = axes[2]
    succ = get("recovery_success_rate_v2")
    ax.plot(n, moving_average(succ, window), color="tab:green", lw=2)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("episode")
    ax.set_ylabel("recovery success rate (V2)")
    ax.set_title("recovery success")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
