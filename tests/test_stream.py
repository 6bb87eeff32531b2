"""The online stream is causal: frames come once, in order, and the future is unreachable."""
import numpy as np
import pytest

from datasets.cache import BevSequence
from datasets.stream import FutureAccessError, Stream


def _seq(n=5):
    return BevSequence('toy', images=np.arange(n * 4, dtype=np.uint8).reshape(n, 2, 2),
                       positions=np.arange(n * 3, dtype=float).reshape(n, 3), times=np.arange(n, dtype=float))


def test_frames_arrive_in_order_once():
    s = Stream(_seq(), env=2)
    got = [f.index for f in s]
    assert got == [0, 1, 2, 3, 4] and list(s) == []
    f = s.past(3)
    assert f.env == 2 and f.time == 3.0 and np.array_equal(f.image, _seq().images[3])


def test_future_access_fails():
    s = Stream(_seq(), env=0)
    s.take(2)
    assert s.past(1).index == 1
    with pytest.raises(FutureAccessError, match='frame 2'):
        s.past(2)
    with pytest.raises(FutureAccessError):
        s.past(-1)


def test_resume_from_position():
    s = Stream(_seq(), env=0, start=3)
    assert [f.index for f in s.take(10)] == [3, 4]
    with pytest.raises(FutureAccessError):
        Stream(_seq(), env=0, start=1).past(1)
