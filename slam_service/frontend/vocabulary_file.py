"""The vocabulary file (notes 7.4.1's vocabulary, stored): a zip archive of a JSON header and NumPy
``.npy`` arrays, no pickle.

Members, in this order:

- ``header.json``: ``{"format": "slam-service-vocabulary", "version": 1, "k", "depth", "metric":
  "hamming" | "l2", "weighting": "tf-idf", "n_nodes", "n_words", "meta": {...}}``; ``meta`` says how
  the vocabulary was made (features, training sequences, seed).
- ``parent.npy``: (n_nodes,) int32, the parent of each node; node 0 is the root (-1), nodes are in
  breadth-first order and a node's children are listed in their cluster order.
- ``centres.npy``: (n_nodes, 32) uint8 packed bits (hamming) or (n_nodes, 128) float32 (l2); row 0 is
  unused (zeros).
- ``word.npy``: (n_nodes,) int32, the word id of each leaf (0 .. n_words - 1 in node order), -1 for
  inner nodes.
- ``idf.npy``: (n_words,) float64, ``log(N / N_w)``.

Members are deflated with a fixed timestamp, so the same vocabulary gives the same file bit for bit.
A reader refuses another format or version, a missing member, an array of the wrong shape or type and
an inconsistent tree with a :class:`VocabularyFileError` naming the file and what is wrong.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.resources
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from slam_service.frontend.vocabulary import BINARY_BYTES, FLOAT_DIM, Vocabulary, VocabularyError
from slam_service.io.array_zip import DAMAGED, npy_bytes, read_npy, zip_bytes

FORMAT: Final = "slam-service-vocabulary"
VERSION: Final = 1
DEFAULT_VOCABULARY: Final = "orb_k10_l4.vocab"
_MEMBERS: Final = ("header.json", "parent.npy", "centres.npy", "word.npy", "idf.npy")


class VocabularyFileError(VocabularyError):
    """A vocabulary file that is not one, is of another version, truncated or corrupted."""


def _payload(vocab: Vocabulary) -> dict[str, bytes]:
    """Each member's uncompressed bytes, by name."""
    header = {
        "format": FORMAT,
        "version": VERSION,
        "k": vocab.k,
        "depth": vocab.depth,
        "metric": vocab.metric,
        "weighting": "tf-idf",
        "n_nodes": vocab.n_nodes,
        "n_words": vocab.n_words,
        "meta": vocab.meta,
    }
    return {
        "header.json": json.dumps(header, indent=1, sort_keys=True).encode() + b"\n",
        "parent.npy": npy_bytes(vocab.parent.astype(np.int32)),
        "centres.npy": npy_bytes(vocab.centres),
        "word.npy": npy_bytes(vocab.word.astype(np.int32)),
        "idf.npy": npy_bytes(vocab.idf.astype(np.float64)),
    }


def vocabulary_bytes(vocab: Vocabulary) -> bytes:
    """The file's bytes (module docstring)."""
    payload = _payload(vocab)
    return zip_bytes(payload, _MEMBERS, compresslevel=9)


def vocabulary_digest(vocab: Vocabulary) -> str:
    """``"sha256:<hex>"`` of the vocabulary's members (their uncompressed bytes, each name and length first,
    in file order): its identity, which a map file records so that it is never queried with another one.
    Of the content, not of the zip, so the deflate library's version does not change it."""
    h = hashlib.sha256()
    for name, data in _payload(vocab).items():
        h.update(f"{name}\0{len(data)}\0".encode())
        h.update(data)
    return f"sha256:{h.hexdigest()}"


def save_vocabulary(vocab: Vocabulary, path: str | os.PathLike[str]) -> None:
    """Write ``vocab`` to ``path`` (module docstring's format)."""
    Path(path).write_bytes(vocabulary_bytes(vocab))


def _check(cond: bool, where: str, what: str) -> None:
    if not cond:
        raise VocabularyFileError(f"{where}: {what}")


def vocabulary_from_bytes(data: bytes, where: str = "vocabulary") -> Vocabulary:
    """A vocabulary read from a file's bytes; ``where`` names the file in errors."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except DAMAGED as e:
        raise VocabularyFileError(f"{where}: not a vocabulary file (not a zip archive: {e})") from None
    try:
        with zf:
            try:
                header_bytes = zf.read("header.json")
            except KeyError:
                raise VocabularyFileError(f"{where}: member header.json is missing") from None
            try:
                header = json.loads(header_bytes)
            except (ValueError, UnicodeDecodeError) as e:
                raise VocabularyFileError(f"{where}: header.json is not valid JSON ({e})") from None
            _check(isinstance(header, dict), where, "header.json is not a JSON object")
            _check(
                header.get("format") == FORMAT, where, f"format is {header.get('format')!r}, not {FORMAT!r}"
            )
            _check(
                header.get("version") == VERSION,
                where,
                f"version {header.get('version')!r} is not supported (this reader reads version {VERSION})",
            )
            arrays = {name: read_npy(zf, name, where, VocabularyFileError) for name in _MEMBERS[1:]}
    except VocabularyFileError:
        raise
    except DAMAGED as e:  # a CRC mismatch, a cut member, a damaged directory entry
        raise VocabularyFileError(f"{where}: corrupted ({type(e).__name__}: {e})") from None
    return _validated(header, arrays, where)


def _validated(header: dict[str, Any], a: dict[str, NDArray], where: str) -> Vocabulary:
    """The vocabulary the header and arrays describe, once they agree with each other."""
    k: Any = header.get("k")
    depth: Any = header.get("depth")
    metric: Any = header.get("metric")
    _check(isinstance(k, int) and k >= 2, where, f"k must be an integer >= 2, got {k!r}")
    _check(isinstance(depth, int) and depth >= 1, where, f"depth must be an integer >= 1, got {depth!r}")
    _check(metric in ("hamming", "l2"), where, f"metric must be hamming or l2, got {metric!r}")
    _check(header.get("weighting") == "tf-idf", where, f"weighting {header.get('weighting')!r} unknown")
    meta = header.get("meta", {})
    _check(isinstance(meta, dict), where, "meta must be a JSON object")
    parent, centres, word, idf = a["parent.npy"], a["centres.npy"], a["word.npy"], a["idf.npy"]
    n = parent.shape[0] if parent.ndim == 1 else -1
    _check(parent.ndim == 1 and parent.dtype == np.int32 and n >= 1, where, "parent must be (n_nodes,) int32")
    _check(header.get("n_nodes") == n, where, f"header says {header.get('n_nodes')} nodes, parent has {n}")
    dim, dtype = (BINARY_BYTES, np.uint8) if metric == "hamming" else (FLOAT_DIM, np.float32)
    _check(
        centres.shape == (n, dim) and centres.dtype == dtype,
        where,
        f"centres must be ({n}, {dim}) {np.dtype(dtype)}, got {centres.shape} {centres.dtype}",
    )
    _check(word.shape == (n,) and word.dtype == np.int32, where, f"word must be ({n},) int32")
    n_words = header.get("n_words")
    _check(
        idf.shape == (n_words,) and idf.dtype == np.float64,
        where,
        f"idf must be ({n_words},) float64, got {idf.shape} {idf.dtype}",
    )
    _check(bool(np.isfinite(idf).all() and (idf >= 0).all()), where, "idf has negative or non-finite values")
    if metric == "l2":
        _check(bool(np.isfinite(centres).all()), where, "centres have non-finite values")
    # the tree: node 0 is the root, every other node's parent comes before it (breadth first)
    _check(parent[0] == -1, where, "node 0 must be the root (parent -1)")
    rest = parent[1:]
    _check(
        bool(((rest >= 0) & (rest < np.arange(1, n))).all()),
        where,
        "a node's parent must be an earlier node",
    )
    has_child = np.zeros(n, bool)
    has_child[rest] = True
    leaves = np.flatnonzero(~has_child)
    _check(
        bool((word[has_child] == -1).all()) and np.array_equal(word[leaves], np.arange(leaves.size)),
        where,
        "words must number the leaves 0, 1, ... in node order (and inner nodes -1)",
    )
    _check(leaves.size == n_words, where, f"{leaves.size} leaves but n_words = {n_words}")
    level = np.zeros(n, np.int64)
    for i in range(1, n):  # parents come first, so one pass sets every level
        level[i] = level[parent[i]] + 1
    _check(int(level.max()) <= depth, where, f"the tree is deeper than depth = {depth}")
    try:
        return Vocabulary(
            k=k, depth=depth, metric=metric, parent=parent, centres=centres, word=word, idf=idf, meta=meta
        )
    except VocabularyError as e:
        raise VocabularyFileError(f"{where}: {e}") from None


def load_vocabulary(path: str | os.PathLike[str]) -> Vocabulary:
    """Read a vocabulary file (module docstring); VocabularyFileError naming the file when it is not a
    valid one."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise VocabularyFileError(f"{p}: cannot read ({e.strerror})") from None
    return vocabulary_from_bytes(data, str(p))


def default_vocabulary_path() -> Path:
    """The vocabulary shipped in the package (``slam_service/data/``, for the pipeline's default features:
    Harris corners with ORB descriptors; ``tools/make_vocabulary.py`` says how it was made)."""
    return Path(str(importlib.resources.files("slam_service").joinpath("data", DEFAULT_VOCABULARY)))


@functools.lru_cache(maxsize=1)
def shipped_vocabulary() -> Vocabulary:
    """The shipped vocabulary, read once per process (every pipeline with a loop closer uses it; a
    vocabulary is never changed once made)."""
    return load_vocabulary(default_vocabulary_path())
