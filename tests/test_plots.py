"""Every plot function writes a readable, non-empty PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from lerobot_anchors.eval.plots import (
    plot_delta_histogram,
    plot_latent_pca,
    plot_success_matrix,
    plot_task_curves,
)

NAMES = ["put the cream cheese in the bowl", "put the bowl on the plate", "turn on the stove", "open drawer"]


def _matrix(n: int = 4, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = np.clip(rng.uniform(0.3, 1.0, (n, n)), 0, 1)
    c[np.tril_indices(n, -2)] = np.nan  # some zero-shot entries not evaluated
    return c


def _assert_png(path: Path, expected: Path) -> None:
    assert path == expected
    assert path.is_file() and path.stat().st_size > 0
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50
    assert float(np.ptp(img[..., :3])) > 0.1  # not a blank canvas


def test_success_matrix_and_curves(tmp_path: Path) -> None:
    c = _matrix()
    _assert_png(plot_success_matrix(c, NAMES, tmp_path / "m.png", title="run"), tmp_path / "m.png")
    out = tmp_path / "sub" / "curves.png"  # parent folder created
    _assert_png(plot_task_curves(c, NAMES, out), out)
    with pytest.raises(ValueError, match="task_names"):
        plot_success_matrix(c, NAMES[:2], tmp_path / "bad.png")
    with pytest.raises(ValueError, match=".png"):
        plot_success_matrix(c, NAMES, tmp_path / "bad.pdf")


def test_latent_pca(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    old = rng.normal(size=(3000, 16))
    new = rng.normal(loc=0.5, size=(800, 16))
    task_ids = rng.integers(0, 3, size=3000)
    out = plot_latent_pca(
        old,
        new,
        tmp_path / "pca.png",
        overlap_idx=np.arange(0, 400),
        disagreement_idx=np.arange(0, 40),
        anchor_idx=np.arange(0, 3000, 30),
        old_task_ids=task_ids,
        max_points=500,
        seed=1,
    )
    _assert_png(out, tmp_path / "pca.png")
    # 1-D latents and no marked sets still plot.
    _assert_png(plot_latent_pca(old[:, :1], new[:, :1], tmp_path / "pca1.png"), tmp_path / "pca1.png")
    with pytest.raises(ValueError, match="anchor_idx"):
        plot_latent_pca(old, new, tmp_path / "x.png", anchor_idx=[5000])
    with pytest.raises(ValueError, match="same latent size"):
        plot_latent_pca(old, new[:, :8], tmp_path / "x.png")


def test_delta_histogram(tmp_path: Path) -> None:
    c = _matrix()
    _assert_png(plot_delta_histogram(c, tmp_path / "h1.png"), tmp_path / "h1.png")
    _assert_png(plot_delta_histogram([c, _matrix(seed=1)], tmp_path / "h2.png"), tmp_path / "h2.png")
    _assert_png(plot_delta_histogram(np.array([0.1, -0.2, 0.0]), tmp_path / "h3.png"), tmp_path / "h3.png")
    with pytest.raises(ValueError, match="no finite"):
        plot_delta_histogram(np.array([[0.5]]), tmp_path / "h4.png")


def test_loss_matrix_plot_is_written(tmp_path):
    from lerobot_anchors.eval.plots import plot_loss_matrix

    nan = float("nan")
    path = plot_loss_matrix([[0.2, 1.7], [nan, 0.1]], ["a", "b"], tmp_path / "loss.png")
    assert path.stat().st_size > 0
    with pytest.raises(ValueError, match="square"):
        plot_loss_matrix([[0.2, 1.7]], ["a"], tmp_path / "bad.png")
