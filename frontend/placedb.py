"""Place-recognition database of one session: keyframe features, an inverted index of their bags of words
(DBoW2 L1 scores, vectorised) and the loop-acceptance state (used by :mod:`vio.frontend.loop`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class KeyframeFeatures:
    """ORB features of one keyframe.

    Attributes:
        kf: keyframe index; t_ns: its time [ns].
        uv: (N, 2) rectified left pixels [px]; desc: (N, 32) uint8 ORB descriptors.
        p_Rl: (N, 3) stereo points in the rectified left camera [m], NaN without depth.
        words, weights: its TF-IDF bag of words.
    """

    kf: int
    t_ns: int
    uv: np.ndarray
    desc: np.ndarray
    p_Rl: np.ndarray
    words: np.ndarray
    weights: np.ndarray


class InvertedIndex:
    """Word -> keyframes posting lists with TF-IDF weights; L1 scoring (DBoW2), vectorised.

    Entries (word, keyframe, weight) live in arrays sorted by word (looked up with
    ``searchsorted``) plus a short unsorted tail of recent additions, merged into the sorted
    part once it holds ``merge_entries`` entries, so a query costs O(matching entries) and an
    addition O(1) amortised. :meth:`discard` drops a keyframe: one not indexed yet is skipped when
    it is added; an indexed one is hidden from queries and its entries go at the next merge.
    """

    def __init__(self, num_words: int, merge_entries: int = 20000) -> None:
        self._num_words = num_words
        self._merge = merge_entries
        self._w = np.zeros(0, np.int64)
        self._kf = np.zeros(0, np.int64)
        self._x = np.zeros(0)
        self._tail: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._tail_len = 0
        self._n = 0
        self._skip: set[int] = set()  # discarded before they were added
        self._hidden: set[int] = set()  # discarded while indexed: entries still in the arrays
        self._added: set[int] = set()  # every indexed keyframe (what discard must tell apart)

    def __len__(self) -> int:
        return self._n

    def add(self, kf: int, words: np.ndarray, weights: np.ndarray) -> None:
        """Index keyframe ``kf``: (M,) word ids and their (M,) weights (ignored if it was discarded)."""
        if kf in self._skip:
            self._skip.discard(kf)
            return
        words = np.asarray(words, np.int64)
        self._added.add(kf)
        self._tail.append((words, np.full(len(words), kf, np.int64), np.asarray(weights, np.float64)))
        self._tail_len += len(words)
        self._n += 1
        if self._tail_len >= self._merge:
            w, k, x = (np.concatenate([a, *t]) for a, *t in zip((self._w, self._kf, self._x), *self._tail))
            if self._hidden:
                keep = ~np.isin(k, np.fromiter(self._hidden, np.int64))
                w, k, x = w[keep], k[keep], x[keep]
                self._hidden.clear()
            order = np.argsort(w, kind="stable")
            self._w, self._kf, self._x = w[order], k[order], x[order]
            self._tail, self._tail_len = [], 0

    def discard(self, kf: int) -> None:
        """Drop keyframe ``kf`` from the index (before or after it was added)."""
        if kf in self._added:
            self._added.discard(kf)
            self._hidden.add(kf)
            self._n -= 1
        else:
            self._skip.add(kf)

    def query(self, words: np.ndarray, weights: np.ndarray) -> dict[int, float]:
        """L1 scores in [0, 1] of every indexed keyframe sharing a word with the query."""
        words = np.asarray(words, np.int64)
        weights = np.asarray(weights, np.float64)
        lo = np.searchsorted(self._w, words, "left")
        cnt = np.searchsorted(self._w, words, "right") - lo
        start = np.cumsum(cnt) - cnt
        idx = np.arange(int(cnt.sum())) - np.repeat(start - lo, cnt)
        kfs, wq, wd = [self._kf[idx]], [np.repeat(weights, cnt)], [self._x[idx]]
        if self._tail:
            tw, tk, tx = (np.concatenate(c) for c in zip(*self._tail))
            dense = np.zeros(self._num_words)
            dense[words] = weights
            hit = dense[tw] != 0
            kfs.append(tk[hit]), wq.append(dense[tw[hit]]), wd.append(tx[hit])
        k, a, b = np.concatenate(kfs), np.concatenate(wq), np.concatenate(wd)
        if self._hidden:
            keep = ~np.isin(k, np.fromiter(self._hidden, np.int64))
            k, a, b = k[keep], a[keep], b[keep]
        if not len(k):
            return {}
        uniq, inv = np.unique(k, return_inverse=True)
        s = np.bincount(inv, weights=np.abs(a) + np.abs(b) - np.abs(a - b)) * 0.5
        return dict(zip(uniq.tolist(), s.tolist()))


def l1_score(words_a: np.ndarray, w_a: np.ndarray, words_b: np.ndarray, w_b: np.ndarray) -> float:
    """DBoW2 L1 score of two L1-normalised bags of words."""
    common, ia, ib = np.intersect1d(words_a, words_b, return_indices=True)
    if not len(common):
        return 0.0
    a, b = w_a[ia], w_b[ib]
    return float(0.5 * np.sum(np.abs(a) + np.abs(b) - np.abs(a - b)))


@dataclass
class Database:
    """Candidate keyframes (an inverted index over their bags of words) and the loop-acceptance state.

    One per session: the run's own keyframes, and those of a loaded map (:meth:`LoopDetector.set_map`).
    ``recent`` holds (query kf, match t_ns) of the last verified queries (temporal consistency).
    """

    index: InvertedIndex
    kfs: dict[int, KeyframeFeatures] = field(default_factory=dict)
    recent: list[tuple[int, int]] = field(default_factory=list)
    last_loop_kf: int | None = None
    candidates: int = 0
    verified: int = 0
    rejected: int = 0
    rejections: dict[str, int] = field(default_factory=dict)

    def remove(self, kf: int) -> None:
        """Drop keyframe ``kf`` (features and index entries): its place is covered by a kept keyframe."""
        self.kfs.pop(kf, None)
        self.index.discard(kf)

    def stats(self) -> dict:
        return {"queries_with_candidates": self.candidates, "verified": self.verified, "rejected": self.rejected,
                "rejections": dict(self.rejections)}
