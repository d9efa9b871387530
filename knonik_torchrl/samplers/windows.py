"""Window geometry: which windows an episode yields and which steps a window covers.

Pure numpy, shared by :class:`~knonik_torchrl.samplers.KnonikWindowSampler` and
:class:`~knonik_torchrl.loaders.KnonikDataset`. The semantics are robomimic's
``SequenceDataset`` (the LIBERO loader): a window is anchored at step ``i`` of an episode
of length ``L`` and covers steps ``i - (frame_stack - 1)`` to ``i + seq_len - 1``; with
``pad=True`` (``pad_frame_stack=True, pad_seq_length=True``) every step is an anchor and
steps outside the episode repeat the edge step (``mask`` False there); with
``pad=False`` only windows that fit entirely inside the episode are used.
"""

from __future__ import annotations

import numpy as np

__all__ = ["window_counts", "first_anchor", "window_steps", "WindowIndex"]


def window_counts(
    lengths: np.ndarray, seq_len: int, *, frame_stack: int = 1, pad: bool = True
) -> np.ndarray:
    """Number of windows each episode yields.

    Examples:
        >>> window_counts(np.array([3, 12]), 10).tolist()
        [3, 12]
        >>> window_counts(np.array([3, 12]), 10, pad=False).tolist()
        [0, 3]
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    if pad:
        return lengths.copy()
    width = frame_stack - 1 + seq_len
    return np.maximum(lengths - width + 1, 0)


def first_anchor(frame_stack: int, pad: bool) -> int:
    """Anchor step of an episode's first window (``frame_stack - 1`` without padding)."""
    return 0 if pad else frame_stack - 1


def window_steps(
    starts: np.ndarray,
    lengths: np.ndarray,
    episodes: np.ndarray,
    anchors: np.ndarray,
    seq_len: int,
    *,
    frame_stack: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Global step indices ``[B, W]`` and validity mask of windows.

    Args:
        starts: first global step of each episode, ``np.int64 [N]``.
        lengths: length of each episode, ``np.int64 [N]``.
        episodes: episode of each window, ``[B]``.
        anchors: anchor step (within its episode) of each window, ``[B]``.
        seq_len: steps after (and including) the anchor.

    Keyword Args:
        frame_stack: the window also covers ``frame_stack - 1`` steps before the anchor.

    Returns:
        ``(index, mask)``: ``index`` clamps out-of-episode steps to the edge step (so
        padded steps repeat it), ``mask`` is False exactly there.

    Examples:
        >>> idx, mask = window_steps(np.array([0, 4]), np.array([4, 3]), np.array([1]),
        ...                          np.array([1]), 4)
        >>> idx.tolist(), mask.astype(int).tolist()
        ([[5, 6, 6, 6]], [[1, 1, 0, 0]])
    """
    episodes = np.asarray(episodes, dtype=np.int64)
    anchors = np.asarray(anchors, dtype=np.int64)
    local = anchors[:, None] + np.arange(-(frame_stack - 1), seq_len, dtype=np.int64)
    length = lengths[episodes][:, None]
    mask = local >= 0
    mask &= local < length
    # np.clip(local, 0, length - 1) in place (clip is maximum, then minimum)
    np.maximum(local, 0, out=local)
    np.minimum(local, length - 1, out=local)
    local += starts[episodes][:, None]
    return local, mask


class WindowIndex:
    """Maps flat window ids to ``(episode, anchor)`` for a fixed set of episode lengths.

    Examples:
        >>> wi = WindowIndex(np.array([3, 12]), 10, pad=False)
        >>> episodes, anchors = wi.locate(np.array([0, 2]))
        >>> len(wi), episodes.tolist(), anchors.tolist()
        (3, [1, 1], [0, 2])
    """

    def __init__(
        self, lengths: np.ndarray, seq_len: int, *, frame_stack: int = 1, pad: bool = True
    ):
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.seq_len = int(seq_len)
        self.frame_stack = int(frame_stack)
        self.pad = bool(pad)
        self.counts = window_counts(self.lengths, seq_len, frame_stack=frame_stack, pad=pad)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        self.anchor0 = first_anchor(frame_stack, pad)
        self._size = int(self.offsets[-1])

    def __len__(self) -> int:
        return self._size

    def locate(self, window_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(episode, anchor)`` of flat window ids."""
        window_ids = np.asarray(window_ids, dtype=np.int64)
        episodes = self.offsets.searchsorted(window_ids, "right")
        episodes -= 1
        anchors = window_ids - self.offsets[episodes]
        if self.anchor0:
            anchors += self.anchor0
        return episodes, anchors

    def window_id(self, episodes: np.ndarray, anchors: np.ndarray) -> np.ndarray:
        """Flat window ids of ``(episode, anchor)`` pairs."""
        return self.offsets[np.asarray(episodes)] + np.asarray(anchors) - self.anchor0

    def steps(self, episodes: np.ndarray, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global step indices and mask (see :func:`window_steps`)."""
        return window_steps(
            self.starts, self.lengths, episodes, anchors, self.seq_len, frame_stack=self.frame_stack
        )
