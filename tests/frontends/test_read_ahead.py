"""``ReadAhead``: events in order, loaded ahead in a thread, the loader's error raised where
the consumer reaches it, and a consumer that leaves early stops the loader."""

from __future__ import annotations

import threading
import time

import pytest

from ngm_frontends.read_ahead import ReadAhead


class Slow:
    """A sized iterable whose items take a while to load (as a dataset's frames do)."""

    def __init__(self, n: int, fail_at: int | None = None) -> None:
        self.n, self.fail_at, self.loaded = n, fail_at, 0

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        for i in range(self.n):
            if i == self.fail_at:
                raise ValueError(f"frame {i} is corrupt")
            time.sleep(0.01)
            self.loaded += 1
            yield i


def test_order_length_and_loading_before_the_first_next() -> None:
    source = Slow(20)
    events = ReadAhead(source, depth=4).start()
    assert len(events) == 20
    time.sleep(0.2)
    assert 4 <= source.loaded <= 6, "loads up to depth ahead while nobody reads"
    assert list(events) == list(range(20))


def test_the_loaders_error_reaches_the_consumer_in_place() -> None:
    got = []
    with pytest.raises(ValueError, match="frame 3 is corrupt"):
        for event in ReadAhead(Slow(10, fail_at=3)):
            got.append(event)
    assert got == [0, 1, 2]


def test_leaving_early_stops_the_loader() -> None:
    source = Slow(1000)
    events = ReadAhead(source, depth=2)
    for event in events:
        if event == 1:
            break
    time.sleep(0.5)
    assert source.loaded < 10
    assert not any(t.name == "ngm-read-ahead" and t.is_alive() for t in threading.enumerate())


def test_depth_must_be_positive() -> None:
    with pytest.raises(ValueError, match="depth"):
        ReadAhead([], depth=0)
