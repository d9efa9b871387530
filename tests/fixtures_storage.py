"""Session-scoped synthetic Knonik datasets for the storage, sampler and loader tests.

Import the fixtures into a test module (``from fixtures_storage import ...``).
"""

from __future__ import annotations

import numpy as np
import pytest

from knonik_torchrl.format import DatasetWriter

# Short episodes of different lengths (one shorter than a window), 2 tasks.
LENGTHS = (12, 7, 20, 15, 9, 18)


@pytest.fixture(scope="session")
def dataset_path(tmp_path_factory, episode_factory):
    """A lossless dataset of ``len(LENGTHS)`` episodes, 16x16 images, tasks 0/1."""
    path = tmp_path_factory.mktemp("knonik") / "ds"
    with DatasetWriter(path, preset="lossless") as writer:
        for i, length in enumerate(LENGTHS):
            writer.add_episode(
                episode_factory(length, size=16, seed=i),
                metadata={"task_id": i % 2, "demo_id": i},
            )
    return str(path)


@pytest.fixture(scope="session")
def decoded(dataset_path):
    """Every episode decoded by the format layer: ``[{key: array}]``."""
    from knonik_torchrl.format import Dataset

    ds = Dataset(dataset_path)
    return [ds.read_episode(i) for i in range(len(ds))]


def as_float32(array: np.ndarray) -> np.ndarray:
    return array.astype(np.float32) if array.dtype.kind == "f" else array
