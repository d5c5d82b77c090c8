"""A batched loader with thread prefetching over any indexable dataset. numpy only.

Items are loaded by a pool of worker threads (`concurrent.futures.ThreadPoolExecutor`; OpenCV and
file I/O release the GIL) a few batches ahead, and are always assembled in the order of the index
sequence, so the batches do not depend on worker timing. Test order is `0..n−1`; training order is
`np.random.default_rng([seed, epoch]).permutation(n)`.

A worker's exception is re-raised in the caller's thread as :class:`LoaderError`, whose message
names the item (via the dataset's `describe(index)` when it has one, e.g. the split-list line) and
carries the original message (which, for the KITTI reader, names the bad file).
"""

from __future__ import annotations

import collections
import concurrent.futures
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from hiacc_jax.data.errors import LoaderError


def stack_items(items: Sequence[dict], label: Callable[[int], str] | None = None) -> dict:
    """Stack item dicts into a batch dict: arrays/numbers -> `np.stack` (new leading axis),
    strings -> list. All items must have the same keys and, per key, the same shape and dtype;
    otherwise LoaderError names the key and which items have which shape, each by ``label(n)``
    (n = position in the batch; default "batch item n" and the item's "path" if it has one)."""
    if not items:
        raise ValueError("cannot stack an empty list of items")
    if label is None:

        def label(n: int) -> str:
            path = items[n].get("path")
            return f"batch item {n}" + (f" ({path})" if isinstance(path, str) else "")

    keys = list(items[0])
    batch = {}
    for n, item in enumerate(items):
        if list(item) != keys:
            raise LoaderError(f"{label(n)} has keys {sorted(item)}, {label(0)} has {sorted(keys)}")
    for key in keys:
        values = [item[key] for item in items]
        if all(isinstance(v, str) for v in values):
            batch[key] = values
            continue
        arrays = [np.asarray(v) for v in values]
        groups: dict[tuple, list[int]] = {}
        for n, a in enumerate(arrays):
            groups.setdefault((a.shape, a.dtype.name), []).append(n)
        if len(groups) != 1:
            raise LoaderError(
                f"key {key!r}: the items of the batch differ in shape/dtype: "
                + "; ".join(
                    f"{shape} {dtype} for {_some(members, label)}"
                    for (shape, dtype), members in groups.items()
                )
            )
        batch[key] = np.stack(arrays)
    return batch


def _some(members: list[int], label: Callable[[int], str], limit: int = 4) -> str:
    """The labels of the first `limit` members, and how many more there are."""
    text = ", ".join(f"[{label(n)}]" for n in members[:limit])
    return text + (f" and {len(members) - limit} more" if len(members) > limit else "")


def _default_item_fn(dataset: Any) -> Callable[[int, int], dict]:
    if hasattr(dataset, "item"):
        return lambda index, epoch: dataset.item(index, epoch=epoch)
    return lambda index, epoch: dataset[index]


class BatchLoader:
    """Batches of `dataset` items, prefetched by worker threads.

    Args:
      dataset: any object with `__len__`; items come from `item_fn(index, epoch)`, by default
        `dataset.item(index, epoch=epoch)` if it exists, else `dataset[index]`.
      batch_size: items per batch.
      shuffle: False -> order 0..n−1 every epoch (test); True -> a permutation seeded by
        (seed, epoch) (train).
      seed: non-negative int for the shuffle.
      drop_last: drop a final batch smaller than `batch_size`.
      num_workers: worker threads; 0 loads in the calling thread.
      prefetch_batches: how many batches ahead of the consumer items are loaded.
      progress: show a progress bar (one tick per batch; plain lines every 10 % when stderr
        is not a terminal, :func:`hiacc_jax.progress.progress_bar`); `desc` labels it.
      item_fn: overrides the item function.
    Iterate with `loader.epoch(e)` (explicit epoch), or `iter(loader)`, which runs epochs 0, 1, 2 …
    on successive calls. `len(loader)` is the number of batches per epoch.
    """

    def __init__(
        self,
        dataset: Any,
        batch_size: int,
        *,
        shuffle: bool = False,
        seed: int = 0,
        drop_last: bool = False,
        num_workers: int = 2,
        prefetch_batches: int = 2,
        progress: bool = False,
        desc: str | None = None,
        item_fn: Callable[[int, int], dict] | None = None,
    ):
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if not (isinstance(num_workers, int) and num_workers >= 0):
            raise ValueError(f"num_workers must be a non-negative int, got {num_workers!r}")
        if not (isinstance(prefetch_batches, int) and prefetch_batches >= 1):
            raise ValueError(f"prefetch_batches must be a positive int, got {prefetch_batches!r}")
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.dataset = dataset
        self.batch_size = batch_size
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.drop_last = bool(drop_last)
        self.num_workers = num_workers
        self.prefetch_batches = prefetch_batches
        self.progress = bool(progress)
        self.desc = desc
        self.item_fn = item_fn if item_fn is not None else _default_item_fn(dataset)
        self._next_epoch = 0

    def __len__(self) -> int:
        n = len(self.dataset)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def order(self, epoch: int) -> np.ndarray:
        """(n,) int64 item indices of `epoch`, before batching."""
        n = len(self.dataset)
        if not self.shuffle:
            return np.arange(n, dtype=np.int64)
        if not (isinstance(epoch, (int, np.integer)) and epoch >= 0):
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        return np.random.default_rng([self.seed, int(epoch)]).permutation(n).astype(np.int64)

    def batch_indices(self, epoch: int) -> list[np.ndarray]:
        """The item indices of each batch of `epoch`."""
        order = self.order(epoch)
        batches = [order[i : i + self.batch_size] for i in range(0, len(order), self.batch_size)]
        if self.drop_last and batches and len(batches[-1]) < self.batch_size:
            batches.pop()
        return batches

    def __iter__(self) -> Iterator[dict]:
        epoch = self._next_epoch
        self._next_epoch += 1
        return self.epoch(epoch)

    def epoch(self, epoch: int) -> Iterator[dict]:
        """Iterate over the batches of `epoch` (dicts of stacked arrays; strings as lists)."""
        batches = self.batch_indices(epoch)
        bar = None
        if self.progress:
            from hiacc_jax.progress import progress_bar

            bar = progress_bar(len(batches), self.desc, "batch")
        try:
            for batch in self._batches(batches, epoch):
                if bar is not None:
                    bar.update(1)
                yield batch
        finally:
            if bar is not None:
                bar.close()

    def _describe(self, index: int) -> str:
        describe = getattr(self.dataset, "describe", None)
        if describe is not None:
            try:
                return f"item {index}, {describe(index)}"
            except Exception:  # noqa: BLE001 - the description must not hide the real error
                pass
        return f"item {index}"

    def _labeller(self, indices: np.ndarray) -> Callable[[int], str]:
        return lambda n: self._describe(int(indices[n]))

    def _load(self, index: int, epoch: int) -> dict:
        try:
            return self.item_fn(int(index), epoch)
        except Exception as exc:
            raise LoaderError(
                f"failed to load {self._describe(int(index))} (epoch {epoch}): "
                f"{type(exc).__name__}: {exc}"
            ) from exc

    def _batches(self, batches: list[np.ndarray], epoch: int) -> Iterator[dict]:
        if self.num_workers == 0:
            for indices in batches:
                yield stack_items([self._load(i, epoch) for i in indices], self._labeller(indices))
            return
        flat = [int(i) for indices in batches for i in indices]
        lookahead = self.prefetch_batches * self.batch_size
        pool = concurrent.futures.ThreadPoolExecutor(
            self.num_workers, thread_name_prefix="hiacc-loader"
        )
        pending: collections.deque = collections.deque()
        try:
            next_submit = 0
            for indices in batches:
                while next_submit < len(flat) and len(pending) < lookahead + len(indices):
                    pending.append(pool.submit(self._load, flat[next_submit], epoch))
                    next_submit += 1
                items = [pending.popleft().result() for _ in indices]
                yield stack_items(items, self._labeller(indices))
        finally:
            for future in pending:
                future.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
