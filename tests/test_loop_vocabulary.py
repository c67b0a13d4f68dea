"""The bag-of-words vocabulary: shipped file, round trip, and clear errors on corrupt files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio.errors import VioError
from vio.frontend.vocabulary import DEFAULT_PATH, Vocabulary, hamming, train


def _random_descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.integers(0, 256, size=(n, 32), dtype=np.uint8)


def test_the_shipped_vocabulary_loads_small_with_ten_thousand_words() -> None:
    voc = Vocabulary.load()
    assert DEFAULT_PATH.stat().st_size < 2_000_000
    assert voc.num_words == 10_000 and voc.branching == 10 and voc.depth == 4
    assert (voc.idf > 0).sum() > 5000
    assert voc.meta["script"] == "benchmarks/train_vocabulary.py"


def test_quantisation_is_deterministic_and_the_bag_of_words_is_l1_normalised() -> None:
    voc = Vocabulary.load()
    desc = _random_descriptors(np.random.default_rng(0), 300)
    w1, w2 = voc.words(desc), voc.words(desc.copy())
    assert np.array_equal(w1, w2) and w1.min() >= 0 and w1.max() < voc.num_words
    words, weights = voc.bow(desc)
    assert np.all(np.diff(words) > 0)
    assert weights.sum() == pytest.approx(1.0)


def test_a_leaf_centre_quantises_to_its_own_word() -> None:
    voc = Vocabulary.load()
    used = np.flatnonzero(voc.idf > 0)[:50]
    centres = voc.levels[-1][used]
    # a leaf centre reaches its own leaf unless an equal-distance sibling path wins earlier
    assert np.mean(voc.words(centres) == used) > 0.9


def test_a_trained_vocabulary_survives_a_save_and_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    centres = _random_descriptors(rng, 8)
    images = []
    for _ in range(20):  # descriptors near 8 prototypes (a few flipped bits)
        idx = rng.integers(0, 8, size=40)
        flips = np.packbits(rng.random((40, 256)) < 0.03, axis=1)
        images.append(np.bitwise_xor(centres[idx], flips))
    voc = train(images, branching=3, depth=2, seed=0, iterations=5)
    path = tmp_path / "voc.npz"
    voc.save(path)
    back = Vocabulary.load(path)
    test = np.concatenate(images[:3])
    assert np.array_equal(voc.words(test), back.words(test))
    assert np.allclose(voc.idf, back.idf)
    # descriptors from the same prototype mostly share a word
    same = hamming(test[:, None, :], test[None, :, :]) < 40
    w = back.words(test)
    assert np.mean((w[:, None] == w[None, :])[same]) > 0.8


@pytest.mark.parametrize("content", [b"", b"not a zip file at all", b"PK\x03\x04 truncated"])
def test_a_corrupt_vocabulary_file_gives_one_line_naming_the_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "broken.npz"
    path.write_bytes(content)
    with pytest.raises(VioError) as err:
        Vocabulary.load(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg and "vocabulary" in msg


def test_a_vocabulary_with_a_wrong_shaped_level_is_rejected(tmp_path: Path) -> None:
    voc = Vocabulary.load()
    bad = Vocabulary(voc.branching, voc.depth, voc.levels[:-1] + (voc.levels[-1][:-1],), voc.idf, voc.meta)
    path = tmp_path / "bad_level.npz"
    bad.save(path)
    with pytest.raises(VioError, match="level_3 has shape"):
        Vocabulary.load(path)


def test_a_missing_vocabulary_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(VioError, match="vocabulary file not found"):
        Vocabulary.load(tmp_path / "nope.npz")


def test_vio_run_with_a_corrupt_vocabulary_exits_with_one_line(tmp_path: Path, v101_head: Path, capsys) -> None:
    from vio.cli import main

    voc = tmp_path / "corrupt.npz"
    voc.write_bytes(b"\x00" * 100)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(f"loop:\n  vocabulary: '{voc}'\n")
    rc = main(["run", str(v101_head), "--out", str(tmp_path / "run"), "--config", str(cfg), "--seconds", "0.5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    # the last stderr line is the error (the lines before it are the progress bar)
    assert str(voc) in err[-1] and "vocabulary" in err[-1] and "Traceback" not in "\n".join(err)
    assert not (tmp_path / "run").exists()
