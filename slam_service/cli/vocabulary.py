"""``slam-service vocabulary``: build a vocabulary of visual words from sequences, or describe one."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


def _add_vocabulary(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vocabulary",
        help="build or describe a vocabulary of visual words (place recognition)",
        description="Vocabularies of visual words for place recognition: a tree of descriptor clusters "
        "made by hierarchical k-means, with tf-idf weights.",
    )
    vsub = p.add_subparsers(dest="vocabulary_command", required=True, metavar="ACTION")
    b = vsub.add_parser(
        "build",
        help="train a vocabulary on the cam0 images of sequences",
        description="Detect features in every --every-th cam0 image of each SEQUENCE (TUM, EuRoC or "
        "KITTI folder or archive) with the pipeline's detector, cluster at most --max-descriptors of "
        "them into a tree of branching factor --k and depth --depth, and weight its words by tf-idf "
        "over the images. The same input and --seed give the same file bit for bit.",
    )
    b.add_argument("sequences", nargs="+", type=Path, metavar="SEQUENCE")
    b.add_argument("--out", type=Path, required=True, help="vocabulary file to write")
    b.add_argument("--features", choices=["orb", "sift"], default="orb", help="descriptor (default orb)")
    b.add_argument(
        "--detector",
        choices=["harris", "harris-multiscale", "orb", "sift"],
        default="harris",
        help="keypoint detector (default harris, the pipeline's)",
    )
    b.add_argument("--max-features", type=int, default=1000, help="features per image (default 1000)")
    b.add_argument("--k", type=int, default=10, help="branching factor (default 10)")
    b.add_argument("--depth", type=int, default=4, help="depth of the tree (default 4)")
    b.add_argument("--every", type=int, default=1, help="use every n-th frame (default 1)")
    b.add_argument(
        "--max-descriptors", type=int, default=200_000, help="descriptors clustered (default 200000)"
    )
    b.add_argument("--iterations", type=int, default=10, help="k-means iterations per node (default 10)")
    b.add_argument("--seed", type=int, default=0)
    b.set_defaults(func=_cmd_build)
    i = vsub.add_parser("info", help="print a vocabulary file's header", description="Print the header.")
    i.add_argument("file", type=Path)
    i.set_defaults(func=_cmd_info)


def _cmd_build(args: argparse.Namespace) -> int:
    from slam_service.frontend.features import FeatureDetector
    from slam_service.frontend.training_descriptors import detector_config, sequence_descriptors
    from slam_service.frontend.vocabulary_file import save_vocabulary
    from slam_service.frontend.vocabulary_training import train_vocabulary
    from slam_service.pipeline.threads import single_threaded_libraries

    for path in args.sequences:
        if not path.exists():
            raise CliError(f"{path}: no such sequence")
    if args.out.is_dir():
        raise CliError(f"{args.out}: is a directory")
    config = detector_config(args.features, args.detector).model_copy(
        update={"max_features": args.max_features}
    )
    detector = FeatureDetector(config)
    command = [*(p.name for p in args.sequences), "--features", args.features, "--detector", args.detector]
    for flag, value in (
        ("--max-features", args.max_features),
        ("--k", args.k),
        ("--depth", args.depth),
        ("--every", args.every),
        ("--max-descriptors", args.max_descriptors),
        ("--iterations", args.iterations),
        ("--seed", args.seed),
    ):
        command += [flag, str(value)]
    # BLAS's and OpenCV's thread pools only slow k-means' small products down (and spin on a shared machine)
    with single_threaded_libraries():
        t0 = time.perf_counter()
        images, sources = [], []
        for path in args.sequences:
            n = 0
            for item in sequence_descriptors(path, detector, args.every):
                images.append(item.descriptors)
                n += 1
            sources.append({"sequence": path.name, "images": n, "every": args.every})
            print(f"{path}: {n} images", file=sys.stderr)
        t1 = time.perf_counter()
        vocab = train_vocabulary(
            images,
            k=args.k,
            depth=args.depth,
            seed=args.seed,
            max_descriptors=args.max_descriptors,
            max_iterations=args.iterations,
            meta={
                "features": config.model_dump(mode="json"),
                "training": sources,
                "command": "slam-service vocabulary build " + shlex.join(command),
            },
        )
        t2 = time.perf_counter()
    save_vocabulary(vocab, args.out)
    print(
        f"wrote {args.out}: {vocab.n_words} words ({vocab.metric}, k = {vocab.k}, depth = {vocab.depth}) from "
        f"{vocab.meta['n_training_descriptors']} of the descriptors of {len(images)} images, "
        f"{args.out.stat().st_size} bytes (features {t1 - t0:.1f} s, training {t2 - t1:.1f} s)"
    )
    return EXIT_OK


def _cmd_info(args: argparse.Namespace) -> int:
    from slam_service.frontend.vocabulary_file import load_vocabulary, vocabulary_digest

    vocab = load_vocabulary(args.file)
    print(
        json.dumps(
            {
                "k": vocab.k,
                "depth": vocab.depth,
                "metric": vocab.metric,
                "n_nodes": vocab.n_nodes,
                "n_words": vocab.n_words,
                "digest": vocabulary_digest(vocab),  # what a map file made with it records
                "meta": vocab.meta,
            },
            indent=1,
        )
    )
    return EXIT_OK
