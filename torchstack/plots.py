"""Figures (matplotlib, Agg): the road with a trajectory (paper Fig. 2b, 3), learning curves
(Fig. 2a) and accumulated rewards (Figs. 4b, 5b)."""
from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .drive.render import draw_crash, draw_road, draw_vehicles  # noqa: E402
from .game.scenario import state_of  # noqa: E402


def draw_trajectory(ax, scenario, states, label=None, color="tab:blue", title=None):
    """Trajectory of flat states on the road. At each state visited: its velocity (o for v = 0,
    > for v = 1, >> for v = 2) and the steps at which the car was there."""
    draw_road(ax, scenario)
    pts = np.array([state_of(scenario, s) for s in states])
    ax.plot(pts[:, 0], pts[:, 1], "-", color=color, lw=2, alpha=0.7, label=label)
    seen = {}
    for k, (p, y, v) in enumerate(pts):
        seen.setdefault((int(p), int(y), int(v)), []).append(k)
    for i, ((p, y, v), steps) in enumerate(seen.items()):
        mark = "o" if v == 0 else ">" * int(v)
        when = ",".join(map(str, steps)) if len(steps) <= 3 else f"{steps[0]}..{steps[-1]}"
        ax.annotate(f"{mark}\n{when}", (p, y), ha="center", va="center", fontsize=8, color=color,
                    xytext=(0, 14 if i % 2 else -16), textcoords="offset points")
        ax.plot([p], [y], "o", color=color, ms=5)
    if title:
        ax.set_title(title, fontsize=10)


def save_trajectory_figure(path, scenario, episodes, titles=None, crashes=None):
    """One road panel per episode (states lists), stacked, each with where it crashed and into what (``crashes``:
    an episode's ``crash`` per panel, None where it did not); saved as PNG."""
    n = len(episodes)
    fig, axes = plt.subplots(n, 1, figsize=(0.75 * scenario.positions + 1.5, 1.2 * scenario.lanes * n + 0.6),
                             squeeze=False)
    for i, states in enumerate(episodes):
        draw_trajectory(axes[i, 0], scenario, states, title=(titles or [None] * n)[i])
        draw_crash(axes[i, 0], (crashes or [None] * n)[i])
    fig.tight_layout()
    _save(fig, path)


def save_drive_strip(path, scenario, states, title=None, columns: int = 3, crash=None):
    """A drive among traffic as a strip of frames (SPEC 14): one road panel per step, the vehicles where
    they are at that step, the car (blue) and its trail, and in the last frame where it crashed and into what
    (``crash``: the episode's); saved as PNG."""
    n = len(states)
    rows = (n + columns - 1) // columns
    w, h = 0.45 * scenario.positions + 1.0, 0.5 * scenario.lanes + 0.9
    fig, axes = plt.subplots(rows, columns, figsize=(w * columns, h * rows), squeeze=False)
    pts = np.array([state_of(scenario, s) for s in states])
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.axis("off")
            continue
        draw_road(ax, scenario)
        draw_vehicles(ax, scenario, i)
        ax.plot(pts[:i + 1, 0], pts[:i + 1, 1], "-", color="tab:blue", lw=1.5, alpha=0.5)
        p, y, v = pts[i]
        ax.add_patch(plt.Rectangle((p - 0.35, y - 0.22), 0.7, 0.44, color="tab:blue", zorder=6))
        ax.set_title(f"step {i}: [{p}, {y}, {v}]", fontsize=8)
        if i == n - 1:
            draw_crash(ax, crash)
        ax.set_xlabel("")
        ax.set_ylabel("")
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def save_curves_figure(path, curves: dict, xlabel="iteration", ylabel="test loss", title=None):
    """``curves``: name -> array [runs, iterations]; mean line and a band of one standard deviation."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, arr in curves.items():
        arr = np.asarray(arr, dtype=float)
        x = np.arange(1, arr.shape[1] + 1)
        mean, std = np.nanmean(arr, 0), np.nanstd(arr, 0)
        ax.plot(x, mean, label=f"{name} (mean of {arr.shape[0]})")
        ax.fill_between(x, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def save_reward_figure(path, series: dict, title=None):
    """``series``: name -> per-step rewards; plots the accumulated reward against the step."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, rewards in series.items():
        ax.plot(np.arange(1, len(rewards) + 1), np.cumsum(rewards), marker="o", label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("driver's accumulated reward")
    if title:
        ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path):
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, ".tmp-" + os.path.basename(path))
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    os.replace(tmp, path)


def save_coefficient_figure(path, names, true, meta, adapted, title=None):
    """Coefficient recovery (the structured model, SPEC 10): one panel per coefficient, driver types
    on the x axis; the true value (star), the meta coefficients (one dot per seed) and the adapted
    ones (mean and one standard deviation over draws).

    ``true [N, K]``, ``meta [seeds, K]``, ``adapted``: type index -> ``[draws, K]``.
    """
    true, meta = np.asarray(true, float), np.asarray(meta, float)
    K, N = len(names), true.shape[0]
    cols = 3
    rows = (K + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.7 * rows), squeeze=False)
    x = np.arange(1, N + 1)
    for i, name in enumerate(names):
        ax = axes[i // cols, i % cols]
        ad = [np.asarray(adapted[k], float)[:, i] for k in range(N)]
        ax.errorbar(x + 0.12, [a.mean() for a in ad], yerr=[a.std() for a in ad], fmt="o", color="tab:blue",
                    capsize=3, label="adapted (mean, sd over draws)")
        for m in meta[:, i]:
            ax.plot(x - 0.12, [m] * N, ".", color="0.55")
        ax.plot([], [], ".", color="0.55", label="meta (one dot per seed)")
        ax.plot(x, true[:, i], "*", ms=12, color="gold", mec="k", label="true", zorder=5)
        ax.set_title(name, fontsize=10)
        ax.set_xticks(x)
        ax.set_xlabel("driver type")
    for j in range(K, rows * cols):
        axes[j // cols, j % cols].axis("off")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    _save(fig, path)


def save_video(frames, path: str, fps: int = 2) -> None:
    """The rgb frames of a drive as an mp4 (moviepy), written atomically."""
    from moviepy import ImageSequenceClip
    tmp = os.path.join(os.path.dirname(path), ".tmp-" + os.path.basename(path))
    ImageSequenceClip(list(frames), fps=fps).write_videofile(tmp, logger=None)
    os.replace(tmp, path)
