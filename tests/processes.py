"""What the parallel-planning tests assert about planner processes once a post has returned."""

from __future__ import annotations

import multiprocessing
import time


def planners_left(grace: float = 10.0) -> list:
    """Child processes still alive after up to ``grace`` s: a planner stopped (terminated, or sent its
    end of work) may take a moment to be reaped under load; one that outlives the grace was left behind.
    (One CI run saw a planner still alive at the instant a failed post returned; not reproduced.)"""
    deadline = time.monotonic() + grace
    while (alive := multiprocessing.active_children()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return alive
