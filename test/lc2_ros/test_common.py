"""lc2_ros.common.settle_heap: start-up objects leave the collector's sight, later garbage
is still collected."""

from __future__ import annotations

import gc
import weakref


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_settle_heap_freezes_what_lives_and_still_collects_later_cycles():
    from lc2_ros.common import settle_heap

    kept = [_Cycle() for _ in range(1000)]  # alive at start-up: the model, the database ...
    try:
        settle_heap()
        assert gc.get_freeze_count() >= len(kept)
        late = _Cycle()  # garbage made while the node runs
        ref = weakref.ref(late)
        del late
        gc.collect()
        assert ref() is None
        # a full collection no longer walks the frozen start-up objects
        assert not any(o is kept[0] for o in gc.get_objects())
    finally:
        gc.unfreeze()
