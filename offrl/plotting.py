"""Learning curves from a run's metrics: normalised score against updates, mean and a +-std band over seeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def eval_curve(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(updates [T], normalised scores [T, seeds]) of the evaluation records of one run."""
    evals = [r for r in records if "eval/normalized_score" in r]
    return (np.array([r["updates"] for r in evals]),
            np.array([np.atleast_1d(r["eval/normalized_score"]) for r in evals]))


def plot_learning_curve(records: list[dict], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    updates, scores = eval_curve(records)
    fig, ax = plt.subplots(figsize=(6, 4))
    if len(updates):
        mean, std = scores.mean(1), scores.std(1)
        ax.plot(updates, mean, marker="o" if len(updates) < 20 else None)
        ax.fill_between(updates, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("gradient updates")
    ax.set_ylabel("D4RL normalised score")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
