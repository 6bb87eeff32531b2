"""utils.window.Window: the last N rows of a per-scan record, oldest first, through wrap-around and a reload."""
import numpy as np
import pytest

from utils.window import Window


def test_the_window_keeps_the_newest_rows_in_order_through_growth_and_wrap_around():
    w = Window(('a', 'b'), capacity=300)  # starts at 256 rows, grows once, then wraps
    for i in range(700):
        w.append(i, -i)
    assert len(w) == 300 and w.rows().shape == (300, 2)
    np.testing.assert_array_equal(w.column('a'), np.arange(400, 700))
    np.testing.assert_array_equal(w.column('b'), -np.arange(400, 700))
    w.clear()
    assert len(w) == 0 and w.rows().shape == (0, 2)


def test_a_reloaded_window_goes_on_from_its_newest_rows():
    w = Window(('s',), capacity=5)
    for i in range(8):
        w.append(i)
    full = Window(('s',), capacity=5)
    full.load_state_dict(w.state_dict())
    full.append(8)  # overwrites the oldest (3)
    np.testing.assert_array_equal(full.column('s'), [4, 5, 6, 7, 8])
    small = Window(('s',), capacity=2)  # a smaller window keeps the newest saved rows
    small.load_state_dict(w.state_dict())
    np.testing.assert_array_equal(small.column('s'), [6, 7])
    with pytest.raises(ValueError, match=r"saved columns \['s'\], expected \['t'\]"):
        Window(('t',), 5).load_state_dict(w.state_dict())
    with pytest.raises(ValueError, match='2 values for the columns'):
        w.append(1, 2)
