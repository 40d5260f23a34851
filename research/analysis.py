"""After a cross-validated run: how much data an operator must collect (support size and inner
steps), and the paper's Fig. 5 embedding analysis (t-SNE and identification accuracy)."""

import json
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from models import checkpoint  # noqa: E402
from models.adaptation import embed  # noqa: E402
from research.data import load_npz  # noqa: E402
from research.evaluation import Protocol, checkpoint_stem, folds_of  # noqa: E402
from research.methods import make  # noqa: E402
from research.protocol import evaluate_users  # noqa: E402
from research.sampling import UserBatches  # noqa: E402

SUPPORT_SIZES = (10, 50, 200, 1000)
INNER_STEPS = tuple(range(11))
SWEEP_METHODS = ("ours", "cavia", "supervised_finetuned")


def _fold_model(out: Path, method: str, fold: int):
    stem = checkpoint_stem(out, method, fold, seed=0)
    return checkpoint.load(stem) if stem.with_suffix(".json").exists() else None


def data_needs(data_path: str, out: str, proto: Protocol) -> str:
    """MSE against support size (5 steps) and against inner steps (1,000 support), per method."""
    torch.set_num_threads(2)
    out = Path(out)
    d = load_npz(data_path)
    folds = folds_of(d.users, proto.folds)
    res = {m: {"support": {}, "steps": {}} for m in SWEEP_METHODS}
    for m in SWEEP_METHODS:
        base = make(m)
        by_size, by_steps = {n: [] for n in SUPPORT_SIZES}, {k: [] for k in INNER_STEPS}
        for f, test in enumerate(folds):
            loaded = _fold_model(out, m, f)
            if loaded is None:
                continue
            net, norm, _, _ = loaded
            data = UserBatches(d.of_users(test), norm, net.config.window)
            for n in SUPPORT_SIZES:
                r = evaluate_users(
                    base, net, norm, data, test, np.random.default_rng(f), n, proto.n_query, proto.repeats
                )
                by_size[n].append(r["adapted_mse"])
            for k in INNER_STEPS:
                meth = make(m, replace(base.cfg, adapt=replace(base.cfg.adapt, steps=k)))
                r = evaluate_users(
                    meth, net, norm, data, test, np.random.default_rng(f), proto.n_support, proto.n_query, proto.repeats
                )
                by_steps[k].append(r["adapted_mse"])
        res[m]["support"] = {n: _stats(v) for n, v in by_size.items() if v}
        res[m]["steps"] = {k: _stats(v) for k, v in by_steps.items() if v}
    (out / "data_needs.json").write_text(json.dumps(res, indent=2))
    _plot_needs(res, out / "data_needs.png")
    text = _needs_markdown(res)
    (out / "data_needs.md").write_text(text)
    return text


def _stats(v):
    return {"mse": float(np.mean(v)), "sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "folds": len(v)}


def _needs_markdown(res) -> str:
    lines = [
        "MSE (normalized units), mean ± sd over folds.",
        "",
        "| support samples | " + " | ".join(res) + " |",
        "|---:|" + "---:|" * len(res),
    ]
    for n in SUPPORT_SIZES:
        lines.append(f"| {n} | " + " | ".join(_cell(res[m]["support"].get(n)) for m in res) + " |")
    lines += ["", "| inner steps (1,000 support) | " + " | ".join(res) + " |", "|---:|" + "---:|" * len(res)]
    for k in INNER_STEPS:
        lines.append(f"| {k} | " + " | ".join(_cell(res[m]["steps"].get(k)) for m in res) + " |")
    return "\n".join(lines) + "\n"


def _cell(s) -> str:
    return f"{s['mse']:.3e} ± {s['sd']:.1e}" if s else "–"


def _plot_needs(res, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for m, r in res.items():
        for ax, key in zip(axes, ("support", "steps"), strict=True):
            xs = sorted(r[key])
            if xs:
                ys = [r[key][x]["mse"] for x in xs]
                es = [r[key][x]["sd"] for x in xs]
                ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=m)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("support samples (5 inner steps)")
    axes[1].set_xlabel("inner steps (1,000 support samples)")
    for ax in axes:
        ax.set_ylabel("query MSE (normalized)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_embeddings(result: dict, path: Path) -> None:
    t = result["tsne"]
    xy, who = np.c_[t["x"], t["y"]], np.array(t["user"])
    unseen = set(result["unseen_users"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    cmap = plt.get_cmap("tab20")
    for ax, highlight in zip(axes, (False, True), strict=True):
        for i, u in enumerate(sorted(set(who.tolist()))):
            m = who == u
            faded = highlight and u not in unseen
            ax.scatter(
                xy[m, 0],
                xy[m, 1],
                s=9,
                color="0.85" if faded else cmap(i % 20),
                label=f"user {u}" + (" (unseen)" if u in unseen else ""),
                zorder=1 if faded else 2,
            )
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].set_title(f"(a) adapted embeddings of {len(set(who.tolist()))} users, one colour each")
    axes[1].set_title("(b) the unseen (test) users highlighted")
    axes[1].legend(fontsize=6, ncol=2, loc="best", markerscale=1.5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def identification_line(result: dict) -> str:
    acc, half = result["identification_accuracy"], result["batches_per_user"] // 2
    return (
        f"User identification from one batch's embedding (nearest centroid, {half} enrolment batches): "
        f"seen users {acc['seen']:.1%}, unseen users {acc['unseen']:.1%}, chance {acc['chance']:.1%}"
    )


def embedding_analysis(
    data_path: str, out: str, proto: Protocol, fold: int = 0, batches: int = 50, batch_size: int = 1000
) -> str:
    """Fig. 5: 50 adapted embeddings per user from fold `fold`'s model, t-SNE, and how well the
    user of a held-out batch is identified from its embedding (nearest user centroid)."""
    from sklearn.manifold import TSNE

    torch.set_num_threads(2)
    out = Path(out)
    d = load_npz(data_path)
    loaded = _fold_model(out, "ours", fold)
    if loaded is None:
        return "no checkpoint of ours for the embedding analysis"
    net, norm, adapt, _ = loaded
    unseen = set(folds_of(d.users, proto.folds)[fold].tolist())
    data = UserBatches(d, norm, net.config.window)
    rng = np.random.default_rng(0)
    emb, who = [], []
    for u in d.users:
        for _ in range(batches):
            b = data.data.index(rng.choice(data.rows[int(u)], batch_size, replace=False))
            with torch.no_grad():
                _, _, phi = embed(net, b, adapt)
            emb.append(phi.detach().reshape(-1).numpy())
            who.append(int(u))
    emb, who = np.array(emb), np.array(who)
    # Identification: centroids from the first half of each user's batches, test on the second half.
    first = np.concatenate([np.flatnonzero(who == u)[: batches // 2] for u in d.users])
    second = np.setdiff1d(np.arange(len(who)), first)
    users = np.array(sorted(d.users))
    centroids = np.stack([emb[first][who[first] == u].mean(0) for u in users])
    dist = ((emb[second][:, None, :] - centroids[None]) ** 2).sum(-1)
    correct = users[dist.argmin(1)] == who[second]
    is_unseen = np.isin(who[second], list(unseen))
    acc = {
        "seen": float(correct[~is_unseen].mean()),
        "unseen": float(correct[is_unseen].mean()),
        "chance": 1 / len(users),
    }
    xy = TSNE(n_components=2, perplexity=30, random_state=0, init="pca").fit_transform(emb)
    result = {
        "fold": fold,
        "unseen_users": sorted(unseen),
        "batches_per_user": batches,
        "batch_size": batch_size,
        "identification_accuracy": acc,
        # The t-SNE map itself, so the figure redraws without the model (`fastadapt results`).
        "tsne": {"x": np.round(xy[:, 0], 3).tolist(), "y": np.round(xy[:, 1], 3).tolist(), "user": who.tolist()},
    }
    plot_embeddings(result, out / "embeddings_tsne.png")
    (out / "embeddings.json").write_text(json.dumps(result, indent=2))
    return identification_line(result)
