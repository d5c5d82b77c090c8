"""BatchLoader: order, seeded shuffling, drop-last, stacking, prefetching, error propagation."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hiacc_jax.data.errors import DataError, LoaderError, MissingFileError
from hiacc_jax.data.loader import BatchLoader, stack_items


class ToyDataset:
    """Items whose content encodes (index, epoch); loading sleeps a pseudo-random time so that
    worker threads finish out of order."""

    def __init__(self, n: int, *, fail_at: int | None = None, sleep_s: float = 0.002):
        self.n, self.fail_at, self.sleep_s = n, fail_at, sleep_s
        self.threads: set[str] = set()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self.n

    def describe(self, index: int) -> str:
        return f"toy_list.txt:{index + 1} (frame_{index:04d}.png)"

    def item(self, index: int, *, epoch: int = 0) -> dict:
        with self._lock:
            self.threads.add(threading.current_thread().name)
        time.sleep(self.sleep_s * ((index * 7919) % 5))
        if index == self.fail_at:
            raise MissingFileError(f"ground image /data/frame_{index:04d}.png does not exist")
        return {
            "x": np.full((2, 3), index, np.float32),
            "epoch": np.array(epoch, np.int64),
            "index": np.array(index, np.int64),
            "path": f"frame_{index:04d}.png",
        }


def indices(batches) -> list[list[int]]:
    return [b["index"].tolist() for b in batches]


def test_test_order_is_deterministic_and_complete():
    ds = ToyDataset(11)
    for workers in (0, 1, 4):
        loader = BatchLoader(ds, batch_size=3, num_workers=workers, prefetch_batches=2)
        assert len(loader) == 4
        got = indices(loader.epoch(0))
        assert got == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10]]
        assert indices(loader.epoch(3)) == got  # no shuffling at test time
    assert any(name.startswith("hiacc-loader") for name in ds.threads)  # really used workers


def test_shuffle_is_seeded_per_epoch():
    ds = ToyDataset(20, sleep_s=0.0)

    def run(seed, epoch, workers):
        loader = BatchLoader(ds, batch_size=4, shuffle=True, seed=seed, num_workers=workers)
        return [i for b in indices(loader.epoch(epoch)) for i in b]

    e0, e0_again, e1 = run(3, 0, 3), run(3, 0, 0), run(3, 1, 2)
    assert e0 == e0_again  # same seed and epoch, any worker count
    assert sorted(e0) == list(range(20)) and sorted(e1) == list(range(20))
    assert e0 != e1 and e0 != list(range(20))  # differs per epoch, really shuffled
    assert run(4, 0, 2) != e0  # differs per seed
    # iter() walks epochs 0, 1, ...
    loader = BatchLoader(ds, batch_size=4, shuffle=True, seed=3, num_workers=2)
    assert [i for b in indices(iter(loader)) for i in b] == e0
    second = list(iter(loader))
    assert [i for b in indices(second) for i in b] == e1
    assert all(int(e) == 1 for b in second for e in b["epoch"])  # the epoch reaches the items


def test_drop_last():
    ds = ToyDataset(10, sleep_s=0.0)
    keep = BatchLoader(ds, batch_size=4, drop_last=False)
    drop = BatchLoader(ds, batch_size=4, drop_last=True)
    assert len(keep) == 3 and len(drop) == 2
    assert [len(b) for b in indices(keep.epoch(0))] == [4, 4, 2]
    assert [len(b) for b in indices(drop.epoch(0))] == [4, 4]
    assert (
        len(list(BatchLoader(ToyDataset(8, sleep_s=0.0), batch_size=4, drop_last=True).epoch(0)))
        == 2
    )


def test_batch_stacking():
    batch = next(iter(BatchLoader(ToyDataset(5, sleep_s=0.0), batch_size=3, num_workers=2)))
    assert batch["x"].shape == (3, 2, 3) and batch["x"].dtype == np.float32
    np.testing.assert_array_equal(batch["x"][:, 0, 0], [0, 1, 2])
    assert batch["epoch"].shape == (3,)
    assert batch["path"] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    with pytest.raises(LoaderError, match="'x'"):
        stack_items([{"x": np.zeros(2)}, {"x": np.zeros(3)}])
    with pytest.raises(LoaderError, match="keys"):
        stack_items([{"x": np.zeros(2)}, {"y": np.zeros(2)}])


@pytest.mark.parametrize("workers", [0, 3])
def test_worker_error_is_reraised_naming_the_file(workers):
    loader = BatchLoader(ToyDataset(9, fail_at=5), batch_size=2, num_workers=workers)
    seen = []
    with pytest.raises(LoaderError) as info:
        for batch in loader.epoch(0):
            seen.append(batch["index"].tolist())
    message = str(info.value)
    assert "toy_list.txt:6 (frame_0005.png)" in message
    assert "/data/frame_0005.png does not exist" in message and "MissingFileError" in message
    assert isinstance(info.value, DataError) and isinstance(info.value.__cause__, MissingFileError)
    assert seen == [[0, 1], [2, 3]]  # the batches before the bad item came through


def test_progress_bar_and_argument_checks(capsys):
    loader = BatchLoader(ToyDataset(6, sleep_s=0.0), batch_size=2, progress=True, desc="toy")
    assert len(list(loader.epoch(0))) == 3
    assert "toy" in capsys.readouterr().err
    for kwargs in (
        {"batch_size": 0},
        {"batch_size": 2, "num_workers": -1},
        {"batch_size": 2, "seed": -1},
        {"batch_size": 2, "prefetch_batches": 0},
    ):
        with pytest.raises(ValueError):
            BatchLoader(ToyDataset(2), **kwargs)


def test_item_fn_and_plain_getitem_datasets():
    class Plain:
        def __len__(self):
            return 3

        def __getitem__(self, i):
            return {"v": np.array([i, i])}

    batch = next(iter(BatchLoader(Plain(), batch_size=3)))
    np.testing.assert_array_equal(batch["v"], [[0, 0], [1, 1], [2, 2]])
    loader = BatchLoader(Plain(), batch_size=3, item_fn=lambda i, e: {"v": np.array(10 * i + e)})
    np.testing.assert_array_equal(next(iter(loader.epoch(2)))["v"], [2, 12, 22])


class RaggedDataset(ToyDataset):
    """Item `odd` has a wider "x" than the others."""

    def __init__(self, n: int, odd: int):
        super().__init__(n, sleep_s=0.0)
        self.odd = odd

    def item(self, index: int, *, epoch: int = 0) -> dict:
        out = super().item(index, epoch=epoch)
        if index == self.odd:
            out["x"] = np.zeros((2, 4), np.float32)
        return out


@pytest.mark.parametrize("workers", [0, 2])
def test_ragged_batch_names_the_items_and_the_key(workers):
    loader = BatchLoader(RaggedDataset(6, odd=4), batch_size=3, num_workers=workers)
    with pytest.raises(LoaderError) as info:
        list(loader.epoch(0))
    message = str(info.value)
    assert "'x'" in message and "(2, 4)" in message and "(2, 3)" in message, message
    # the odd item by its dataset index and description, and the others it disagrees with
    assert "item 4, toy_list.txt:5 (frame_0004.png)" in message, message
    assert "item 3, toy_list.txt:4 (frame_0003.png)" in message, message
    # without a loader: positions in the batch and each item's path
    with pytest.raises(LoaderError) as info:
        stack_items([{"x": np.zeros(2), "path": "a.png"}, {"x": np.zeros(3), "path": "b.png"}])
    message = str(info.value)
    assert "batch item 0 (a.png)" in message and "batch item 1 (b.png)" in message, message
    assert "'x'" in message and "(3,)" in message
