"""Place recognition: retrieval of true revisits by our bag of words (ORB and SIFT vocabularies) against
pycolmap's vocabulary-tree retrieval on the same keyframes, and the query time of our inverted index with
10,000 keyframes in it.

Run: ``.venv/bin/python -m benchmarks.place_recognition --sequence data/euroc_v102_rendered
[--vocabulary ORB_FILE ...] [--sift-vocabulary FILE --training SEQUENCE ...] [--every 10]``: the
training sequences are those of ``tools/make_vocabulary.py`` (data/vocabulary_training/), the SIFT
vocabulary is built from them by ``slam-service vocabulary build --features sift --detector sift``.

Keyframes are every ``--every``-th cam0 frame. Two keyframes show the same place when their camera
centres are within ``--radius`` m and their optical axes within ``--angle`` degrees (ground truth); a
query's temporal neighbours (within ``--gap`` s) are excluded from the database, as a loop closer
excludes covisible keyframes. For each query with at least one true revisit: recall@k (a true revisit
among the first k) and precision@k (the share of the first k that are true revisits).

pycolmap's tree (``VisualIndex``) is trained on the SIFT descriptors of the same training images as our
SIFT vocabulary, with as many visual words (10,000), and queried with ``VocabTreePairGenerator`` over a
``pycolmap.Database`` of the keyframes (``VisualIndex.query`` returns nothing to Python in 4.2.1); it
cannot exclude, so it is asked for more images and the excluded ones are dropped from its ranking.

The speed part fills an index with ``--keyframes`` (10,000) keyframe vectors made from real ones: the ORB
vectors of every fifth frame of the sequence, each replicated with a fifth of its words replaced by
words drawn from the words' frequency in the real vectors and its weights scaled by log-normal noise
(sigma 0.3), then queried with the vectors of other frames (k = 10, 20 ids excluded). One room seen
thirty times over is a worst case for an inverted file: every query word has long lists.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray

from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.observer import decode_image
from slam_service.frontend.place_index import PlaceIndex
from slam_service.frontend.training_descriptors import detector_config, sequence_descriptors
from slam_service.frontend.vocabulary import BowVector, Vocabulary
from slam_service.frontend.vocabulary_file import default_vocabulary_path, load_vocabulary
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.threads import single_threaded_libraries

N_SPEED = 10_000
TOP_K = (1, 5, 10)


@dataclass(frozen=True)
class Keyframes:
    t_s: NDArray[np.float64]
    centres: NDArray[np.float64]  # (n, 3) camera centres in the world
    axes: NDArray[np.float64]  # (n, 3) optical axes (camera z) in the world
    orb: list[NDArray]
    sift: list[NDArray]
    sift_uv: list[NDArray]


def _features(seq_path: Path, every: int) -> Keyframes:
    orb_det = FeatureDetector(detector_config("orb"))
    sift_det = FeatureDetector(detector_config("sift", "sift"))
    with open_sequence(seq_path) as seq:
        gt = seq.ground_truth_cam0()
        if gt is None:
            raise SystemExit(f"{seq_path}: no ground truth")
        t, centres, axes, orb, sift, uv = [], [], [], [], [], []
        for i, frame in enumerate(seq.frames()):
            if i % every:
                continue
            j = int(np.searchsorted(gt.t_ns, frame.t_ns))
            if j >= len(gt.t_ns) or gt.t_ns[j] != frame.t_ns:
                raise SystemExit(f"{frame.image.name}: no ground-truth pose at its timestamp")
            T = gt.poses[j]
            img = decode_image(frame.image.load(), cv2.IMREAD_GRAYSCALE, frame.image.name)
            f_orb, f_sift = orb_det.detect(img), sift_det.detect(img)
            t.append(frame.t_ns * 1e-9)
            centres.append(T[:3, 3])
            axes.append(T[:3, 2])
            orb.append(f_orb.descriptors)
            sift.append(f_sift.descriptors)
            uv.append(f_sift.uv.astype(np.float32))
    return Keyframes(np.array(t), np.array(centres), np.array(axes), orb, sift, uv)


def _same_place(kf: Keyframes, radius: float, angle_deg: float) -> NDArray[np.bool_]:
    d = np.linalg.norm(kf.centres[:, None] - kf.centres[None], axis=2)
    cos = np.clip(kf.axes @ kf.axes.T, -1.0, 1.0)
    return (d <= radius) & (cos >= np.cos(np.radians(angle_deg)))


def _excluded(kf: Keyframes, gap_s: float) -> NDArray[np.bool_]:
    return np.abs(kf.t_s[:, None] - kf.t_s[None]) < gap_s


def _ours(vocab: Vocabulary, descriptors: list[NDArray], excluded: NDArray, k: int) -> list[list[int]]:
    vectors = [vocab.transform(d) for d in descriptors]
    index = PlaceIndex(vocab.n_words)
    for i, v in enumerate(vectors):
        index.add(i, v)
    return [
        [m.kf_id for m in index.query(v, k, exclude=set(np.flatnonzero(excluded[i]).tolist()))]
        for i, v in enumerate(vectors)
    ]


def _colmap_u8(d: NDArray[np.float32]) -> NDArray[np.uint8]:
    """OpenCV SIFT descriptors as COLMAP stores them: L1-root normalised, times 512, as bytes
    (COLMAP's ``FeatureDescriptorsToUnsignedByte`` after ``L1RootNormalizeFeatureDescriptors``)."""
    x = d.astype(np.float64)
    x = np.sqrt(x / np.maximum(np.abs(x).sum(axis=1, keepdims=True), 1e-12))
    return np.clip(np.round(512.0 * x), 0, 255).astype(np.uint8)


def _colmap_tree(training: list[NDArray], n_words: int, max_descriptors: int, seed: int, path: Path) -> float:
    """Train pycolmap's VisualIndex on SIFT descriptors and write it; returns the seconds it took."""
    data = np.concatenate([_colmap_u8(d) for d in training if len(d)])
    if data.shape[0] > max_descriptors:
        data = data[np.sort(np.random.default_rng(seed).choice(data.shape[0], max_descriptors, False))]
    t0 = time.perf_counter()
    index = pycolmap.VisualIndex.create(128, 64)
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = n_words
    options.num_threads = 1
    index.build(
        options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, data.astype(np.float32))
    )
    index.write(str(path))
    return time.perf_counter() - t0


def _colmap(
    kf: Keyframes, tree: Path, db_path: Path, excluded: NDArray, k: int
) -> tuple[list[list[int]], float]:
    """pycolmap's ranking of the keyframes for each keyframe (excluded ones dropped), and the seconds of
    the pair generation."""
    db = pycolmap.Database.open(str(db_path))
    cam = db.write_camera(
        pycolmap.Camera(model="PINHOLE", width=752, height=480, params=[458.0, 457.0, 367.0, 248.0])
    )
    image_id = []
    for i, (uv, d) in enumerate(zip(kf.sift_uv, kf.sift, strict=True)):
        iid = db.write_image(pycolmap.Image(name=f"kf{i:05d}.png", camera_id=cam))
        db.write_keypoints(iid, uv)
        db.write_descriptors(
            iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, _colmap_u8(d))
        )
        image_id.append(iid)
    row = {iid: i for i, iid in enumerate(image_id)}
    options = pycolmap.VocabTreePairingOptions()
    options.vocab_tree_path = str(tree)
    options.num_images = k + int(excluded.sum(axis=1).max()) + 1
    options.num_threads = 1
    t0 = time.perf_counter()
    pairs = pycolmap.VocabTreePairGenerator(options, db).all_pairs()
    elapsed = time.perf_counter() - t0
    db.close()
    ranked: list[list[int]] = [[] for _ in image_id]
    for a, b in pairs:  # each query's pairs come in the order of its retrieval scores
        qi, di = row[a], row[b]
        if not excluded[qi, di] and len(ranked[qi]) < k:
            ranked[qi].append(di)
    return ranked, elapsed


def _scores(ranked: list[list[int]], truth: NDArray, excluded: NDArray) -> dict[str, float]:
    positives = truth & ~excluded
    queries = np.flatnonzero(positives.any(axis=1))
    out: dict[str, float] = {"queries": float(queries.size)}
    for k in TOP_K:
        hits = [positives[q, ranked[q][:k]] for q in queries]
        out[f"R@{k}"] = float(np.mean([h.any() for h in hits]))
        out[f"P@{k}"] = float(np.mean([h.sum() / k for h in hits]))
    return out


def _perturbed(rng: np.random.Generator, base: BowVector, word_p: NDArray, n_words: int) -> BowVector:
    keep = rng.random(len(base)) >= 0.2
    new_words = rng.choice(n_words, int((~keep).sum()), p=word_p)
    words = np.concatenate([base.words[keep], new_words])
    weights = np.concatenate([base.weights[keep], rng.choice(base.weights, new_words.size)])
    weights = weights * np.exp(rng.normal(0.0, 0.3, weights.size))
    uniq, inv = np.unique(words, return_inverse=True)
    w = np.bincount(inv, weights=weights)
    return BowVector(uniq.astype(np.int32), w / w.sum())


def _speed_frames(seq_path: Path) -> tuple[list[NDArray], list[NDArray]]:
    """ORB descriptors of frames 0, 5, 10, ... (the index's) and 2, 7, 12, ... (its queries)."""
    orb_det = FeatureDetector(detector_config("orb"))
    base: list[NDArray] = []
    queries: list[NDArray] = []
    with open_sequence(seq_path) as seq:
        for i, frame in enumerate(seq.frames()):
            if i % 5 in (0, 2):
                img = decode_image(frame.image.load(), cv2.IMREAD_GRAYSCALE, frame.image.name)
                (base if i % 5 == 0 else queries).append(orb_det.detect(img).descriptors)
    return base, queries


def _speed(
    vocab: Vocabulary, frames: tuple[list[NDArray], list[NDArray]], seed: int, n_keyframes: int = N_SPEED
) -> dict[str, float]:
    transform_ms = []
    base: list[BowVector] = []
    queries: list[BowVector] = []
    for descriptors, out in [(d, base) for d in frames[0]] + [(d, queries) for d in frames[1]]:
        t0 = time.perf_counter()
        out.append(vocab.transform(descriptors))
        transform_ms.append((time.perf_counter() - t0) * 1e3)
    rng = np.random.default_rng(seed)
    counts = np.zeros(vocab.n_words)
    for v in base:
        counts[v.words] += 1
    word_p = counts / counts.sum()
    index = PlaceIndex(vocab.n_words)
    entries = [
        b if i < len(base) else _perturbed(rng, b, word_p, vocab.n_words)
        for i, b in enumerate(base * (n_keyframes // len(base) + 1))
    ][:n_keyframes]
    posting_length = np.zeros(vocab.n_words, np.int64)
    t0 = time.perf_counter()
    for i, v in enumerate(entries):
        index.add(i, v)
    add_s = time.perf_counter() - t0
    for v in entries:
        posting_length[v.words] += 1
    picks = rng.choice(len(queries), min(200, len(queries)), replace=False)
    query_ms = []
    for qi in picks.tolist():
        exclude = set(rng.choice(n_keyframes, 20, replace=False).tolist())
        t0 = time.perf_counter()
        index.query(queries[qi], 10, exclude=exclude)
        query_ms.append((time.perf_counter() - t0) * 1e3)
    q = np.array(query_ms)
    return {
        "n_words": float(vocab.n_words),
        "postings_per_query": float(
            np.mean([posting_length[queries[i].words].sum() for i in picks.tolist()])
        ),
        "real_vectors": float(len(base)),
        "words_per_vector": float(np.mean([len(v) for v in base])),
        "add_ms": add_s * 1e3 / n_keyframes,
        "query_p50_ms": float(np.percentile(q, 50)),
        "query_p90_ms": float(np.percentile(q, 90)),
        "query_max_ms": float(q.max()),
        "transform_p50_ms": float(statistics.median(transform_ms)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", type=Path, default=Path("data/euroc_v102_rendered"))
    p.add_argument(
        "--training", type=Path, nargs="*", default=[], help="sequences pycolmap's tree is trained on"
    )
    p.add_argument(
        "--vocabulary", type=Path, nargs="+", default=None, help="ORB vocabularies (default: the shipped one)"
    )
    p.add_argument(
        "--sift-vocabulary", type=Path, default=None, help="our SIFT vocabulary of the same training"
    )
    p.add_argument("--skip-colmap", action="store_true", help="leave pycolmap's retrieval out")
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--training-every", type=int, default=1)
    p.add_argument("--radius", type=float, default=0.5)
    p.add_argument("--angle", type=float, default=20.0)
    p.add_argument("--gap", type=float, default=5.0)
    p.add_argument("--colmap-words", type=int, default=10_000)
    p.add_argument("--colmap-max-descriptors", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-speed", action="store_true", help="leave the index speed out")
    p.add_argument(
        "--keyframes", type=int, default=N_SPEED, help=f"keyframes in the index (default {N_SPEED})"
    )
    args = p.parse_args(argv)

    orb_paths = args.vocabulary or [default_vocabulary_path()]
    orb_vocabs = [load_vocabulary(path) for path in orb_paths]
    build_s = pair_s = None
    with single_threaded_libraries():
        t0 = time.perf_counter()
        kf = _features(args.sequence, args.every)
        truth = _same_place(kf, args.radius, args.angle)
        excluded = _excluded(kf, args.gap)
        k = max(TOP_K)
        results = {}
        for path, vocab in zip(orb_paths, orb_vocabs, strict=True):
            name = f"ours, ORB, {path.name} (k={vocab.k}, L={vocab.depth}, {vocab.n_words} words)"
            results[name] = _scores(_ours(vocab, kf.orb, excluded, k), truth, excluded)
        if args.sift_vocabulary is not None:
            sv = load_vocabulary(args.sift_vocabulary)
            name = f"ours, SIFT, {args.sift_vocabulary.name} (k={sv.k}, L={sv.depth}, {sv.n_words} words)"
            results[name] = _scores(_ours(sv, kf.sift, excluded, k), truth, excluded)
        if not args.skip_colmap:
            if not args.training:
                raise SystemExit("--training is needed for pycolmap's tree (or --skip-colmap)")
            sift_det = FeatureDetector(detector_config("sift", "sift"))
            training = [
                item.descriptors
                for path in args.training
                for item in sequence_descriptors(path, sift_det, args.training_every)
            ]
            with tempfile.TemporaryDirectory() as tmp:
                tree = Path(tmp) / "tree.bin"
                build_s = _colmap_tree(
                    training, args.colmap_words, args.colmap_max_descriptors, args.seed, tree
                )
                ranked, pair_s = _colmap(kf, tree, Path(tmp) / "db.db", excluded, k)
            name = f"pycolmap VocabTreePairGenerator, SIFT ({args.colmap_words} words)"
            results[name] = _scores(ranked, truth, excluded)
        speeds = []
        if not args.skip_speed:
            frames = _speed_frames(args.sequence)
            speeds = [
                (path, _speed(vocab, frames, args.seed, args.keyframes))
                for path, vocab in zip(orb_paths, orb_vocabs, strict=True)
            ]
        total_s = time.perf_counter() - t0

    print(
        f"Keyframes: every {args.every}th frame of {args.sequence.name} ({len(kf.t_s)}); same place: centres within "
        f"{args.radius} m and optical axes within {args.angle} deg; temporal neighbours within {args.gap} s excluded; "
        f"{int((truth & ~excluded).sum()) // 2} true revisit pairs.\n"
    )
    cols = ["queries", *[f"R@{k}" for k in TOP_K], *[f"P@{k}" for k in TOP_K]]
    print("| method | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for name, r in results.items():
        cells = [f"{int(r['queries'])}"] + [f"{r[c]:.3f}" for c in cols[1:]]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if build_s is not None and pair_s is not None:
        print(
            f"\npycolmap: tree built in {build_s:.1f} s, pairs for {len(kf.t_s)} keyframes in {pair_s:.1f} s"
        )
    if speeds:
        print(
            f"\nIndex with {args.keyframes} keyframes (real ORB vectors of every fifth frame, replicated and perturbed), "
            "queried with 200 vectors of other frames (k = 10, 20 ids excluded):\n"
        )
        print(
            "| vocabulary | words | words a vector | postings a query | query p50 ms | p90 ms | max ms | add ms | transform ms |"
        )
        print("|---" * 9 + "|")
        for path, sp in speeds:
            print(
                f"| {path.name} | {int(sp['n_words'])} | {sp['words_per_vector']:.0f} | {sp['postings_per_query']:.0f} | "
                f"{sp['query_p50_ms']:.2f} | {sp['query_p90_ms']:.2f} | {sp['query_max_ms']:.2f} | {sp['add_ms']:.3f} | "
                f"{sp['transform_p50_ms']:.2f} |"
            )
    print(
        f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared, loaded), "
        f"Python {platform.python_version()}, numpy {np.__version__}, OpenCV {cv2.__version__}, "
        f"pycolmap {version('pycolmap')}; total {total_s:.0f} s; libraries single-threaded.\n"
        f"Command: .venv/bin/python -m benchmarks.place_recognition {' '.join(sys.argv[1:])}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
