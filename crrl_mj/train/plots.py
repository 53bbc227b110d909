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


def plot_recovery_diagnostics(diagnostics: dict[str, Any], path: str | Path, *,
                              vehicle: str = "v2", title: str = "Recovery diagnostics") -> Path:
    """Four panels from :func:`crrl_mj.eval.metrics.recovery_diagnostics`: the duration
    histogram per trigger, recovery outcomes, the longest continuous contact per episode, and
    episode reward against contact steps (with its R^2) for ``vehicle``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(20, 4.2))
    ax = axes[0]
    hist = diagnostics.get("histogram", {})
    labels = list(next(iter(hist.values()), {}).keys())
    x = np.arange(len(labels))
    bottom = np.zeros(len(labels))
    for trigger, colour in (("collision", "tab:red"), ("off_road", "tab:orange"), ("stalled", "tab:blue")):
        counts = np.array([hist.get(trigger, {}).get(label, 0) for label in labels], dtype=float)
        ax.bar(x, counts, bottom=bottom, color=colour, label=trigger)
        bottom += counts
    ax.set_xticks(x, labels, rotation=45)
    ax.set_xlabel("recovery duration (steps)")
    ax.set_ylabel("finished recoveries")
    ax.set_title(f"durations (median {diagnostics.get('median_duration', float('nan')):.0f}, "
                 f"1-step {100 * diagnostics.get('one_step_share', float('nan')):.0f} %)")
    ax.legend()
    ax = axes[1]
    names = ("success", "timeout", "interrupted")
    shares = [diagnostics.get(f"{n}_share", float("nan")) for n in names]
    ax.bar(names, shares, color=("tab:green", "tab:red", "tab:gray"))
    ax.set_ylim(0, 1)
    ax.set_title(f"outcomes of {diagnostics.get('recoveries', 0)} recoveries; reverse "
                 f"{100 * diagnostics.get('reverse_action_share', float('nan')):.0f} % of actions")
    episodes = [e for e in diagnostics.get("episodes", []) if e["vehicle"] == vehicle]
    ax = axes[2]
    ax.plot(np.arange(1, len(episodes) + 1), [e["longest_contact"] for e in episodes], "o-",
            color="tab:red", ms=3)
    ax.axhline(40, color="k", ls="--", lw=1, label="respawn at 40")
    respawns = sum(diagnostics.get("respawns", {}).values())
    ax.set_title(f"longest continuous contact ({vehicle}); respawns: {respawns}")
    ax.set_xlabel("episode (file order)")
    ax.set_ylabel("steps")
    ax.legend()
    ax = axes[3]
    contact = [e["contact_steps"] for e in episodes]
    reward = [e["reward"] for e in episodes]
    ax.scatter(contact, reward, s=10, color="tab:purple")
    r2 = diagnostics.get("vehicles", {}).get(vehicle, {}).get("reward_vs_contact_r2", float("nan"))
    ax.set_title(f"episode reward vs contact steps ({vehicle}), R^2 = {r2:.2f}")
    ax.set_xlabel("contact steps")
    ax.set_ylabel("episode reward")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
