"""`make bench`: every benchmark in turn (camera models, pose graphs, the pipeline)."""

from __future__ import annotations

import sys

from benchmarks import bench_camera, bench_pipeline, bench_pose_graphs


def main() -> int:
    for name, mod in (
        ("camera", bench_camera),
        ("pose graphs", bench_pose_graphs),
        ("pipeline", bench_pipeline),
    ):
        print(f"\n## {name}\n", flush=True)
        mod.main([])
    return 0


if __name__ == "__main__":
    sys.exit(main())
