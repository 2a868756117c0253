"""The live shape refit's child process: ``python -m workers.tracker.refit_child``.

:class:`~workers.tracker.pipeline.FrameTracker` (``background_init=True``) runs the
several-frame shape refit here rather than on a thread: the refit is seconds of Python
around small arrays, and a thread would hold the tracking thread's interpreter lock
for most of them. The protocol is one pickle each way over the pipes the parent made:
stdin carries ``(model, poses, hulls, voxel_size, nice, mode, floor)`` (mode ``"full"``:
:func:`~workers.tracker.init.refit_body`, ``"legs"``:
:func:`~workers.tracker.init.refit_legs`; ``floor``: the world z the hulls stand on, or
None), stdout gets back
``("ok", (fit, refitted_model))`` or ``("error", message)``. A fresh interpreter, not a
fork, so the parent's sockets and threads stay its own; it lowers its own priority by
``nice`` and exits as soon as its parent is gone (a watchdog thread), so it cannot
outlive the tracker.
"""

from __future__ import annotations

import os
import pickle
import sys
import threading
import time


def _exit_with_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(1)
        time.sleep(0.5)


def main() -> int:
    """Read the job from stdin, refit, write the result to stdout."""
    parent = os.getppid()
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    model, poses, hulls, voxel_size, nice, mode, floor = pickle.load(sys.stdin.buffer)
    try:
        os.nice(int(nice))
    except OSError:  # not permitted: run at the parent's priority
        pass
    from workers.tracker.init import REFITS

    try:
        fit = REFITS[mode](model.dims, model.shape, poses, hulls, voxel_size, floor=floor)
        reply: tuple[str, object] = ("ok", (fit, model.with_shape(fit.dims, fit.shape)))
    except Exception as exc:  # reported to the parent, which raises it on its thread
        reply = ("error", f"{type(exc).__name__}: {exc}")
    pickle.dump(reply, sys.stdout.buffer, protocol=pickle.HIGHEST_PROTOCOL)
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
