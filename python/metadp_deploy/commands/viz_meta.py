"""``metadp-deploy viz-meta``: the t-SNE picture of a checkpoint's meta vectors (MetaDP Figs. 1, 4, 6).

One panel per stored snapshot (``init``, ``stage-0``, ..., ``final``) plus the checkpoint's own weights,
each point labelled with its meta-manipulation label. Reads only the checkpoint's files (no model is built).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

HELP = "plot the t-SNE of a checkpoint's meta-manipulation vectors, labelled by meta label"

logger = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint", type=Path, help="checkpoint folder, or a run folder (its latest checkpoint)"
    )
    parser.add_argument("--out", type=Path, default=Path("meta.png"), help="output image (.png/.pdf/.svg)")
    parser.add_argument(
        "--perplexity", type=float, default=None, help="t-SNE perplexity (default: min(30, labels - 1))"
    )
    parser.add_argument("--seed", type=int, default=0, help="t-SNE random state")
    parser.add_argument(
        "--snapshots",
        choices=("all", "final"),
        default="all",
        help="plot every stored snapshot (init, stages) or only the checkpoint's vectors",
    )


def embed_2d(vectors: Any, perplexity: float | None, seed: int) -> tuple[Any, str]:
    """``(n, F)`` → ``(n, 2)`` by t-SNE (PCA below 4 vectors). Returns points and method."""
    import numpy as np

    x = np.asarray(vectors, dtype=np.float64)
    n = x.shape[0]
    if n < 2:
        return np.zeros((n, 2)), "single point"
    if n < 4:
        centred = x - x.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        pts = centred @ vt[:2].T
        if pts.shape[1] < 2:
            pts = np.concatenate([pts, np.zeros((n, 2 - pts.shape[1]))], axis=1)
        return pts, "PCA"
    from metadp_deploy._optional import require_package

    manifold = require_package("sklearn.manifold", extra="viz", dist_name="scikit-learn")
    perp = perplexity if perplexity is not None else float(min(30, n - 1))
    if not 0 < perp < n:
        raise ValueError(f"--perplexity: expected 0 < perplexity < {n} (the number of labels), got {perp}")
    tsne = manifold.TSNE(n_components=2, perplexity=perp, init="pca", random_state=seed)
    return tsne.fit_transform(x), f"t-SNE (perplexity {perp:g})"


def main(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from metadp_deploy.fileio import atomic_path
    from metadp_deploy.policy.checkpoint import load_checkpoint

    ckpt = load_checkpoint(args.checkpoint)
    labels = list(ckpt.model_cfg.meta_labels)
    key = "control.meta_embedding.weight"
    if key not in ckpt.weights:
        raise ValueError(f"{ckpt.path}: this model has no meta vectors (trained with use_meta = false)")
    panels: list[tuple[str, Any]] = []
    if args.snapshots == "all":
        panels += [(name, t) for name, t in ckpt.meta_snapshots.items() if name != "final"]
    panels.append((f"checkpoint (step {ckpt.step})", ckpt.weights[key]))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for ax, (name, vectors) in zip(axes[0], panels, strict=True):
        if tuple(vectors.shape) != (len(labels), ckpt.model_cfg.width):
            raise ValueError(
                f"{ckpt.path}: snapshot {name!r} has shape {tuple(vectors.shape)}, expected "
                f"({len(labels)}, {ckpt.model_cfg.width})"
            )
        pts, method = embed_2d(vectors.float().numpy(), args.perplexity, args.seed)
        for i, lab in enumerate(labels):
            ax.scatter(pts[i, 0], pts[i, 1], s=90, color=cmap(i % 10), label=lab)
            ax.annotate(lab, (pts[i, 0], pts[i, 1]), textcoords="offset points", xytext=(6, 6), fontsize=9)
        ax.set_title(f"{name}\n{method}", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][-1].legend(fontsize=8, loc="best")
    fig.suptitle("meta-manipulation vectors")
    fig.tight_layout()
    suffix = args.out.suffix or ".png"
    with atomic_path(args.out, suffix=suffix) as tmp:
        fig.savefig(tmp, dpi=120, format=suffix.lstrip("."))
    plt.close(fig)
    sys.stdout.write(
        json.dumps({"out": str(args.out), "panels": [p[0] for p in panels], "labels": labels}) + "\n"
    )
    return 0
