"""The KITTI benchmark's test splits as model inputs (``test1`` same area, ``test2`` another)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from hiacc_jax.config import ModelConfig
from hiacc_jax.data.kitti import KittiCrossView
from hiacc_jax.eval.prediction import ModelInputs, reader_ranges


def kitti_test_splits(
    root: str | os.PathLike,
    model_config: ModelConfig,
    *,
    sat_side_px: int | None,
    grd_hw: tuple[int, int],
    preset: str = "default",
    names: Sequence[str] = ("test1", "test2"),
) -> dict[str, ModelInputs]:
    """``{"Test1": ..., "Test2": ...}`` over ``<root>/<name>_files.txt`` (KITTI layout)."""
    out = {}
    for name in names:
        ds = KittiCrossView(
            root,
            Path(root) / f"{name}_files.txt",
            split="test",
            grd_hw=tuple(grd_hw),
            **reader_ranges(model_config.lm),
            preset=preset,
        )
        out[name.capitalize()] = ModelInputs(ds, sat_side_px)
    return out


__all__ = ["kitti_test_splits"]
