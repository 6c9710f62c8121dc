"""Vocabulary tree: known answers on synthetic descriptor clusters, the vectorised descent against a
one-descriptor-at-a-time reference, tf-idf against a hand computation, determinism, and the file format
(round trip bit for bit; truncated, corrupted or wrong-version files give a clear error)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_service.config import DetectorConfig
from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.vocabulary import Vocabulary, VocabularyError
from slam_service.frontend.vocabulary_file import (
    VocabularyFileError,
    default_vocabulary_path,
    load_vocabulary,
    save_vocabulary,
    vocabulary_bytes,
    vocabulary_digest,
    vocabulary_from_bytes,
)
from slam_service.frontend.vocabulary_training import train_vocabulary

REPO = Path(__file__).resolve().parents[2]


def _flip(rng: np.random.Generator, packed: np.ndarray, n_bits: int) -> np.ndarray:
    """``packed`` (32 bytes) with ``n_bits`` distinct random bits flipped."""
    bits = np.unpackbits(packed)
    bits[rng.choice(256, n_bits, replace=False)] ^= 1
    return np.packbits(bits)


def _binary_hierarchy(seed: int, k: int = 3, per_leaf: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors in k x k leaf clusters: k random top centres (about 128 bits apart), k leaf centres 2
    bits from their top centre, each repeated ``per_leaf`` times. Returns descriptors (n, 32) and each
    one's leaf cluster (n,).

    Seeding in proportion to the distance then puts the root's k seeds in k different top groups with a
    probability of about 98 % (a second seed in a group is about 4 bits from the first, the others about
    128), and a group's k distinct leaves become its children."""
    rng = np.random.default_rng(seed)
    desc, label = [], []
    for a in range(k):
        top = rng.integers(0, 256, 32, dtype=np.uint8)
        for b in range(k):
            leaf = _flip(rng, top, 2)
            desc += [leaf] * per_leaf
            label += [a * k + b] * per_leaf
    return np.array(desc, np.uint8), np.array(label)


def _binary_flat(seed: int, k: int = 4, per_cluster: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """k clusters about 128 bits apart, each descriptor at most 1 bit from its centre."""
    rng = np.random.default_rng(seed)
    centres = rng.integers(0, 256, (k, 32), dtype=np.uint8)
    desc = [_flip(rng, centres[c], int(rng.integers(0, 2))) for c in range(k) for _ in range(per_cluster)]
    return np.array(desc, np.uint8), np.repeat(np.arange(k), per_cluster)


def _float_hierarchy(seed: int, k: int = 3, per_leaf: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """k x k leaf clusters of float descriptors: top centres about 1e4 apart, leaves about 14 apart
    within a group, descriptors 0.01 from their leaf (k-means++ picks one seed per cluster but with a
    probability of order (14 / 1e4)^2 at the root and (0.01 / 14)^2 below it)."""
    rng = np.random.default_rng(seed)
    desc, label = [], []
    for a in range(k):
        top = rng.normal(0, 1000, 128)
        for b in range(k):
            leaf = top + rng.normal(0, 1, 128)
            desc.append(leaf + rng.normal(0, 0.001, (per_leaf, 128)))
            label += [a * k + b] * per_leaf
    return np.concatenate(desc).astype(np.float32), np.array(label)


def _reference_word(vocab: Vocabulary, d: np.ndarray) -> int:
    """One descriptor's word by walking the tree node by node (the oracle of the vectorised descent)."""
    node = 0
    while vocab.word[node] < 0:
        kids = [int(c) for c in np.flatnonzero(vocab.parent == node)]
        if vocab.metric == "hamming":
            dist = [int(np.unpackbits(np.bitwise_xor(d, vocab.centres[c])).sum()) for c in kids]
        else:
            dist = [float(((vocab.centres[c].astype(np.float64) - d) ** 2).sum()) for c in kids]
        node = kids[int(np.argmin(dist))]
    return int(vocab.word[node])


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("kind", ["binary", "float"])
def test_far_apart_clusters_are_the_words(kind: str, seed: int) -> None:
    desc, label = (_binary_hierarchy if kind == "binary" else _float_hierarchy)(seed)
    images = [desc[i::5] for i in range(5)]
    vocab = train_vocabulary(images, k=3, depth=2, seed=seed)
    assert vocab.n_words == 9
    words = vocab.words_of(desc)
    # each leaf cluster is one word and no two clusters share one
    for c in range(9):
        assert np.unique(words[label == c]).size == 1
    assert np.unique(words[np.unique(label, return_index=True)[1]]).size == 9
    if kind == "binary":  # a descriptor one bit off its leaf still finds it
        rng = np.random.default_rng(seed)
        noisy = np.array([_flip(rng, d, 1) for d in desc])
        assert np.array_equal(vocab.words_of(noisy), words)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hamming_kmedians_finds_the_clusters(seed: int) -> None:
    desc, label = _binary_flat(seed)
    vocab = train_vocabulary([desc[i::3] for i in range(3)], k=4, depth=1, seed=seed)
    assert vocab.n_words == 4
    words = vocab.words_of(desc)
    assert [np.unique(words[label == c]).size for c in range(4)] == [1, 1, 1, 1]
    assert np.unique(words).size == 4


@pytest.mark.parametrize("kind", ["binary", "float"])
def test_vectorised_descent_equals_walking_the_tree(kind: str) -> None:
    rng = np.random.default_rng(7)
    if kind == "binary":
        images = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(6)]
    else:
        images = [rng.random((300, 128), dtype=np.float32) for _ in range(6)]
    vocab = train_vocabulary(images, k=4, depth=3, seed=3, max_descriptors=1000)
    assert vocab.n_words > 16  # a real tree, not one level
    query = images[0][:200]
    assert vocab.words_of(query).tolist() == [_reference_word(vocab, d) for d in query]


def test_image_vector_is_the_tf_idf_histogram() -> None:
    desc, label = _binary_hierarchy(0)
    by_cluster = [desc[label == c] for c in range(9)]
    # training images: image i holds clusters 0..i (so cluster c is in 9 - c of the 9 images); one level
    # of k = 9 makes each of the 9 distinct descriptors a word whatever the seeding
    images = [np.concatenate(by_cluster[: i + 1]) for i in range(9)]
    vocab = train_vocabulary(images, k=9, depth=1, seed=0)
    word_of = [int(vocab.words_of(by_cluster[c][:1])[0]) for c in range(9)]
    idf = np.log(9 / (9 - np.arange(9)))
    np.testing.assert_allclose(vocab.idf[word_of], idf, rtol=0, atol=1e-12)
    # an image with 3, 2, 1 descriptors of clusters 8, 5, 0 (cluster 0 is in every image: idf 0)
    img = np.concatenate([by_cluster[8][:3], by_cluster[5][:2], by_cluster[0][:1]])
    v = vocab.transform(img)
    expected = np.zeros(vocab.n_words)
    expected[word_of[8]] = 3 / 6 * idf[8]
    expected[word_of[5]] = 2 / 6 * idf[5]
    expected /= expected.sum()
    np.testing.assert_allclose(v.dense(vocab.n_words), expected, rtol=0, atol=1e-12)
    assert v.words.tolist() == sorted([word_of[8], word_of[5]])


def test_same_seed_same_vocabulary_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    images = [rng.integers(0, 256, (400, 32), dtype=np.uint8) for _ in range(5)]
    a = vocabulary_bytes(train_vocabulary(images, k=5, depth=3, seed=11, max_descriptors=1500))
    b = vocabulary_bytes(train_vocabulary(images, k=5, depth=3, seed=11, max_descriptors=1500))
    c = vocabulary_bytes(train_vocabulary(images, k=5, depth=3, seed=12, max_descriptors=1500))
    assert a == b
    assert a != c


def test_float_training_is_deterministic() -> None:
    rng = np.random.default_rng(6)
    images = [rng.random((300, 128), dtype=np.float32) for _ in range(4)]
    a = vocabulary_bytes(train_vocabulary(images, k=4, depth=2, seed=1))
    b = vocabulary_bytes(train_vocabulary(images, k=4, depth=2, seed=1))
    assert a == b


def test_training_refuses_bad_input() -> None:
    with pytest.raises(VocabularyError, match="every training image is empty"):
        train_vocabulary([np.zeros((0, 32), np.uint8)])
    with pytest.raises(VocabularyError, match=r"\(N, 32\) uint8"):
        train_vocabulary([np.zeros((5, 16), np.uint8)])
    with pytest.raises(VocabularyError, match="image 1 has l2"):
        train_vocabulary([np.zeros((5, 32), np.uint8), np.zeros((5, 128), np.float32)])
    with pytest.raises(VocabularyError, match="k >= 2"):
        train_vocabulary([np.zeros((5, 32), np.uint8)], k=1)


def _small_vocab() -> Vocabulary:
    desc, _ = _binary_hierarchy(0)
    return train_vocabulary([desc[i::3] for i in range(3)], k=3, depth=2, seed=0, meta={"features": "test"})


def test_file_round_trip_is_bit_identical(tmp_path: Path) -> None:
    vocab = _small_vocab()
    path = tmp_path / "v.vocab"
    save_vocabulary(vocab, path)
    back = load_vocabulary(path)
    assert vocabulary_bytes(back) == path.read_bytes()
    for name in ("parent", "centres", "word", "idf"):
        a, b = getattr(vocab, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert (back.k, back.depth, back.metric, back.meta) == (vocab.k, vocab.depth, vocab.metric, vocab.meta)
    desc, _ = _binary_hierarchy(1)
    assert np.array_equal(back.words_of(desc), vocab.words_of(desc))


def test_digest_names_the_content_not_the_zip(tmp_path: Path) -> None:
    vocab = _small_vocab()
    digest = vocabulary_digest(vocab)
    assert digest.startswith("sha256:") and len(digest) == 7 + 64
    save_vocabulary(vocab, tmp_path / "v.vocab")
    assert vocabulary_digest(load_vocabulary(tmp_path / "v.vocab")) == digest
    # the same members stored uncompressed: another file, the same vocabulary, the same digest
    with zipfile.ZipFile(tmp_path / "v.vocab") as src, zipfile.ZipFile(tmp_path / "w.vocab", "w") as dst:
        for name in src.namelist():
            dst.writestr(name, src.read(name), compress_type=zipfile.ZIP_STORED)
    assert (tmp_path / "w.vocab").read_bytes() != (tmp_path / "v.vocab").read_bytes()
    assert vocabulary_digest(load_vocabulary(tmp_path / "w.vocab")) == digest
    # one weight, or the meta, changed: another vocabulary
    idf = vocab.idf.copy()
    idf[0] += 1e-9
    other = dataclasses.replace(vocab, idf=idf)
    assert vocabulary_digest(other) != digest
    other = dataclasses.replace(vocab, meta={})
    assert vocabulary_digest(other) != digest


def test_truncated_file_gives_a_clear_error() -> None:
    data = vocabulary_bytes(_small_vocab())
    for n in (0, 10, len(data) // 3, len(data) // 2, len(data) - 30, len(data) - 1):
        with pytest.raises(VocabularyFileError, match=r"v\.vocab: "):
            vocabulary_from_bytes(data[:n], "v.vocab")


def test_corrupted_file_gives_a_clear_error() -> None:
    data = bytearray(vocabulary_bytes(_small_vocab()))
    # every fifth byte flipped in turn: a clear error (CRC, zip structure or array checks) or, for a byte the
    # reader does not use (e.g. a zip timestamp), a valid file; never another exception
    for at in range(0, len(data), 5):
        bad = bytearray(data)
        bad[at] ^= 0xFF
        try:
            vocabulary_from_bytes(bytes(bad), "v.vocab")
        except VocabularyFileError as e:
            assert str(e).startswith("v.vocab: ")
        # a flip in a field the reader does not use (e.g. a zip timestamp) may leave a valid file


def _rewritten(data: bytes, name: str, content: bytes) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, content if info.filename == name else src.read(info.filename))
    return out.getvalue()


def test_wrong_version_format_or_content_is_named() -> None:
    data = vocabulary_bytes(_small_vocab())
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        header = json.loads(zf.read("header.json"))
    cases = [
        ({**header, "version": 2}, "version 2 is not supported"),
        ({**header, "format": "dbow2"}, "format is 'dbow2'"),
        ({**header, "n_words": header["n_words"] + 1}, "idf must be"),
        ({**header, "metric": "l2"}, "centres must be"),
    ]
    for h, message in cases:
        with pytest.raises(VocabularyFileError, match=message):
            vocabulary_from_bytes(_rewritten(data, "header.json", json.dumps(h).encode()), "v.vocab")
    with pytest.raises(VocabularyFileError, match=r"header\.json is not valid JSON"):
        vocabulary_from_bytes(_rewritten(data, "header.json", b"{"), "v.vocab")
    buf = io.BytesIO()
    np.save(buf, np.zeros(3, np.int32))
    with pytest.raises(VocabularyFileError, match="parent"):
        vocabulary_from_bytes(_rewritten(data, "parent.npy", buf.getvalue()), "v.vocab")
    with pytest.raises(VocabularyFileError, match="not a vocabulary file"):
        vocabulary_from_bytes(b"DBoW2 text vocabulary\n10 6 0 0\n", "v.vocab")


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(VocabularyFileError, match=r"nope\.vocab: cannot read"):
        load_vocabulary(tmp_path / "nope.vocab")


def test_shipped_vocabulary_fits_the_pipelines_features() -> None:
    path = default_vocabulary_path()
    assert path.stat().st_size < 1_000_000
    vocab = load_vocabulary(path)
    assert (vocab.k, vocab.depth, vocab.metric, vocab.n_words) == (10, 4, "hamming", 10_000)
    assert vocab.meta["features"] == DetectorConfig().model_dump(mode="json")
    assert np.isfinite(vocab.idf).all() and (vocab.idf > 0).mean() > 0.99
    # a sample image (simulated, not in the training set) spreads over many words
    img = cv2.imread(
        str(REPO / "data" / "sample" / "rgb" / sorted(os.listdir(REPO / "data" / "sample" / "rgb"))[0])
    )
    v = vocab.transform(FeatureDetector().detect(img).descriptors)
    assert len(v) > 200
