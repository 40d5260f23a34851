"""Pictures of the data: one episode on the table, and several users' handle paths side by side."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from airhockey import table as T  # noqa: E402
from research.data import Dataset  # noqa: E402


def _draw_table(ax):
    L, W, g = T.LENGTH, T.WIDTH, T.GOAL_WIDTH
    ax.add_patch(plt.Rectangle((-L / 2, -W / 2), L, W, fill=False, lw=2))
    ax.plot([0, 0], [-W / 2, W / 2], color="0.7", lw=1)
    for x in (-L / 2, L / 2):
        ax.plot([x, x], [-g / 2, g / 2], color="crimson", lw=5)
    ax.set_xlim(-L / 2 - 0.05, L / 2 + 0.05)
    ax.set_ylim(-W / 2 - 0.05, W / 2 + 0.05)
    ax.set_aspect("equal")


def plot_episode(d: Dataset, user: int, episode: int, path: Path, seconds: float = 4.0) -> Path:
    rate = d.meta.get("sampling_rate_hz", 100.0)
    rows = np.flatnonzero((d.user == user) & (d.episode == episode))[: int(seconds * rate)]
    s, f = d.state[rows], d.robot[rows]
    fig, ax = plt.subplots(figsize=(10, 5.6))
    _draw_table(ax)
    ax.plot(s[:, 8], s[:, 9], ".", ms=2, color="k", label="puck")
    ax.plot(s[:, 0], s[:, 1], color="tab:blue", lw=1.5, label="user's mallet")
    ax.plot(s[:, 4], s[:, 5], color="tab:orange", lw=1.5, label="opponent's mallet")
    every = rows[:: max(1, len(rows) // 40)] - rows[0]
    ax.quiver(
        s[every, 0],
        s[every, 1],
        f[every, 0],
        f[every, 1],
        color="tab:green",
        width=0.003,
        scale=60,
        label="robot guidance (N)",
    )
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"user {user}, trial {episode}: first {len(rows) / rate:.1f} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_users(d: Dataset, path: Path, n_users: int = 4, seconds: float = 20.0) -> Path:
    rate = d.meta.get("sampling_rate_hz", 100.0)
    users = d.users[:n_users]
    fig, axes = plt.subplots(1, len(users), figsize=(3.2 * len(users), 3.4), sharex=True, sharey=True)
    for ax, u in zip(np.atleast_1d(axes), users, strict=True):
        rows = np.flatnonzero(d.user == u)[: int(seconds * rate)]
        h = d.human[rows] * 100
        ax.plot(h[:, 0], h[:, 1], lw=0.6)
        ax.set_title(f"user {u}", fontsize=9)
        ax.set_xlabel("handle x (cm)")
        ax.set_aspect("equal")
    np.atleast_1d(axes)[0].set_ylabel("handle y (cm)")
    fig.suptitle(f"Handle paths, first {seconds:.0f} s of each user's trials")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_population(d: Dataset, out_dir) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    u = int(d.users[0])
    e = int(np.unique(d.episode[d.user == u])[0])
    return [plot_episode(d, u, e, out / "episode.png"), plot_users(d, out / "users.png")]
