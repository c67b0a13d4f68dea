"""Bag-of-binary-words vocabulary for ORB descriptors (place recognition).

A complete vocabulary tree of ``branching ** depth`` leaves (the words), built by
hierarchical k-majority clustering (k-medians in Hamming space: a cluster centre
is the bitwise majority of its members, k-means++ seeding with Hamming
distances), as in DBoW2 (Galvez-Lopez and Tardos, 2012). Each word has an IDF
weight ``log(N_images / n_images_with_word)`` (0 for words never seen in
training). A descriptor is quantised by descending the tree, comparing it with
the ``branching`` children of its node at each level.

The shipped vocabulary ``frontend/data/orb_vocabulary.npz`` is trained by
``benchmarks/train_vocabulary.py`` (see ``frontend/data/README.md``).

File format (``.npz``, no pickles): ``format`` (str, "vio-orb-vocabulary"),
``version`` (int), ``branching``, ``depth``, ``level_<l>`` (uint8,
``(branching ** (l + 1), 32)`` centres of level l), ``idf`` (float32,
``(branching ** depth,)``), ``meta`` (str, JSON: how it was trained).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vio.errors import VioError

FORMAT = "vio-orb-vocabulary"
VERSION = 1
DESCRIPTOR_BYTES = 32  # ORB: 256 bits
DEFAULT_PATH = Path(__file__).resolve().parent / "data" / "orb_vocabulary.npz"



def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between (..., 32) uint8 descriptors, broadcasting -> (...) int."""
    x = np.ascontiguousarray(np.bitwise_xor(a, b))
    return np.bitwise_count(x.view(np.uint64)).sum(axis=-1, dtype=np.int32)


def _check_descriptors(desc: np.ndarray) -> np.ndarray:
    desc = np.asarray(desc)
    if desc.ndim != 2 or desc.shape[1] != DESCRIPTOR_BYTES or desc.dtype != np.uint8:
        raise VioError(f"vocabulary: expected (N, {DESCRIPTOR_BYTES}) uint8 ORB descriptors, "
                       f"got {desc.shape} {desc.dtype}")
    return desc


@dataclass(frozen=True)
class Vocabulary:
    """A complete vocabulary tree.

    Attributes:
        branching: children per node (k).
        depth: levels below the root (L); words = k ** L.
        levels: per level l, (k ** (l + 1), 32) uint8 centres; the children of node i of
            level l - 1 are rows ``i * k .. i * k + k - 1`` of level l.
        idf: (k ** L,) float32 inverse document frequency of each word (0: never seen).
        meta: how it was trained (free-form, JSON-serialisable).
    """

    branching: int
    depth: int
    levels: tuple[np.ndarray, ...]
    idf: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def num_words(self) -> int:
        return self.branching ** self.depth

    # ------------------------------------------------------------------ use
    def words(self, desc: np.ndarray) -> np.ndarray:
        """(N, 32) uint8 descriptors -> (N,) int64 word ids in [0, num_words)."""
        desc = _check_descriptors(desc)
        k = self.branching
        node = np.zeros(len(desc), np.int64)
        children = np.arange(k)
        for centres in self.levels:
            idx = node[:, None] * k + children[None, :]  # (N, k)
            d = hamming(centres[idx], desc[:, None, :])
            node = idx[np.arange(len(desc)), np.argmin(d, axis=1)]
        return node

    def bow(self, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TF-IDF bag of words, L1-normalised: (word ids (M,) int64 sorted, weights (M,) float64)."""
        if len(desc) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        w, counts = np.unique(self.words(desc), return_counts=True)
        weights = counts / counts.sum() * self.idf[w].astype(np.float64)
        keep = weights > 0
        w, weights = w[keep], weights[keep]
        s = weights.sum()
        return w, (weights / s if s > 0 else weights)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the vocabulary as an uncompressed-pickle-free ``.npz``."""
        arrays = {f"level_{l}": c for l, c in enumerate(self.levels)}
        np.savez_compressed(
            path, format=np.array(FORMAT), version=np.array(VERSION), branching=np.array(self.branching),
            depth=np.array(self.depth), idf=self.idf.astype(np.float32), meta=np.array(json.dumps(self.meta)),
            **arrays,
        )

    @classmethod
    def load(cls, path: str | Path = DEFAULT_PATH) -> "Vocabulary":
        """Read a vocabulary file; any problem raises :class:`VioError` with one line naming the file."""
        path = Path(path)

        def bad(reason: str) -> VioError:
            return VioError(f"{path}: not a valid vio ORB vocabulary ({reason})")

        if not path.is_file():
            raise VioError(f"{path}: vocabulary file not found")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as err:
            raise bad(f"unreadable: {type(err).__name__}") from None
        for key in ("format", "version", "branching", "depth", "idf", "meta"):
            if key not in data:
                raise bad(f"missing '{key}'")
        if str(data["format"]) != FORMAT:
            raise bad(f"format is '{data['format']}'")
        if int(data["version"]) != VERSION:
            raise bad(f"version {int(data['version'])}, this build reads {VERSION}")
        k, depth = int(data["branching"]), int(data["depth"])
        if not (2 <= k <= 64 and 1 <= depth <= 8):
            raise bad(f"branching {k}, depth {depth} out of range")
        levels = []
        for l in range(depth):
            c = data.get(f"level_{l}")
            if c is None:
                raise bad(f"missing 'level_{l}'")
            if c.dtype != np.uint8 or c.shape != (k ** (l + 1), DESCRIPTOR_BYTES):
                raise bad(f"level_{l} has shape {c.shape} {c.dtype}, expected ({k ** (l + 1)}, 32) uint8")
            levels.append(np.ascontiguousarray(c))
        idf = data["idf"]
        if idf.shape != (k ** depth,) or not np.all(np.isfinite(idf)) or np.any(idf < 0):
            raise bad(f"idf has shape {idf.shape} or non-finite/negative values")
        try:
            meta = json.loads(str(data["meta"]))
        except json.JSONDecodeError:
            raise bad("meta is not JSON") from None
        return cls(k, depth, tuple(levels), idf.astype(np.float32), meta)


# ----------------------------------------------------------------------------- training


def _kmeanspp(desc: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding with Hamming distances: (k, 32) centres drawn from ``desc``."""
    centres = [desc[rng.integers(len(desc))]]
    d = hamming(desc, centres[0][None, :]).astype(np.float64)
    for _ in range(1, k):
        p = d ** 2
        s = p.sum()
        i = int(rng.integers(len(desc))) if s <= 0 else int(rng.choice(len(desc), p=p / s))
        centres.append(desc[i])
        d = np.minimum(d, hamming(desc, desc[i][None, :]))
    return np.stack(centres)


def _kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Cluster (N, 32) descriptors into k: returns ((k, 32) centres, (N,) labels)."""
    centres = _kmeanspp(desc, k, rng)
    bits = np.unpackbits(desc, axis=1)
    labels = np.zeros(len(desc), np.int64)
    for it in range(iterations):
        new = np.argmin(hamming(desc[:, None, :], centres[None, :, :]), axis=1)
        if it > 0 and np.array_equal(new, labels):
            break
        labels = new
        for c in range(k):
            m = labels == c
            if m.any():
                centres[c] = np.packbits(bits[m].mean(axis=0) > 0.5)
    return centres, labels


def train(descriptors_per_image: list[np.ndarray], branching: int = 10, depth: int = 4, seed: int = 0,
          iterations: int = 10, meta: dict | None = None) -> Vocabulary:
    """Train a vocabulary tree.

    Args:
        descriptors_per_image: one (N_i, 32) uint8 ORB descriptor array per training image
            (the image grouping gives the IDF weights).
        branching, depth: tree shape (k, L).
        seed: seed of k-means++ seeding.
        iterations: k-majority iterations per node.
        meta: provenance stored in the file.
    """
    descs = [_check_descriptors(d) for d in descriptors_per_image]
    if not descs or sum(len(d) for d in descs) < branching:
        raise VioError("vocabulary: too few training descriptors")
    all_desc = np.concatenate(descs)
    image_of = np.concatenate([np.full(len(d), i, np.int64) for i, d in enumerate(descs)])
    rng = np.random.default_rng(seed)
    k = branching
    levels = [np.zeros((k ** (l + 1), DESCRIPTOR_BYTES), np.uint8) for l in range(depth)]
    # members[i] = indices of descriptors in node i of the current level
    members = [np.arange(len(all_desc))]
    for l in range(depth):
        nxt: list[np.ndarray] = []
        for i, idx in enumerate(members):
            sub = all_desc[idx]
            if len(np.unique(sub, axis=0)) > k:
                centres, labels = _kmajority(sub, k, rng, iterations)
                # quantisation takes the first of tied centres: re-assign as it will
                labels = np.argmin(hamming(sub[:, None, :], centres[None, :, :]), axis=1)
            else:
                uniq = np.unique(sub, axis=0) if len(sub) else np.zeros((1, DESCRIPTOR_BYTES), np.uint8)
                centres = np.concatenate([uniq, np.repeat(uniq[-1:], k - len(uniq), axis=0)])
                labels = (np.argmin(hamming(sub[:, None, :], centres[None, :, :]), axis=1) if len(sub)
                          else np.zeros(0, np.int64))
            levels[l][i * k:(i + 1) * k] = centres
            nxt += [idx[labels == c] for c in range(k)]
        members = nxt
    n_images = len(descs)
    idf = np.zeros(k ** depth, np.float32)
    for w, idx in enumerate(members):
        n_w = len(np.unique(image_of[idx]))
        if n_w:
            idf[w] = np.log(n_images / n_w)
    info = {"branching": k, "depth": depth, "seed": seed, "iterations": iterations,
            "training_images": n_images, "training_descriptors": int(len(all_desc))} | (meta or {})
    return Vocabulary(k, depth, tuple(levels), idf, info)
