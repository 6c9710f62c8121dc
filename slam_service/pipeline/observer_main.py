"""The observer process's main loop (``python -m slam_service.pipeline.observer_main``; ``observe.py``).

Protocol on stdin / stdout, each message a pickle: first ``(SensorSetup, PipelineConfig)``, then one
``_EncodedFrame`` per frame (``None`` ends the process); for each frame the reply is
``(observation, stage timings)`` or ``(None, exception)``. Frames are answered in the order they came.
"""

from __future__ import annotations

import pickle
import sys


def main() -> int:
    from slam_service.pipeline.observe import _start_observer, observe_encoded

    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    setup, config = pickle.load(stdin)
    _start_observer(setup, config)
    while True:
        try:
            encoded = pickle.load(stdin)
        except EOFError:
            return 0
        if encoded is None:
            return 0
        try:
            reply: tuple[object, object] = observe_encoded(encoded)
        except Exception as e:  # the frame's error goes back to the caller, the process goes on
            reply = (None, e)
        pickle.dump(reply, stdout, protocol=pickle.HIGHEST_PROTOCOL)
        stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
