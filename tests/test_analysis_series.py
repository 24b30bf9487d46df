"""rig.record.analysis.odom_series: the arrays of a list it has seen are its own fresh copies, and a
changed list is read again."""

from __future__ import annotations

import numpy as np

from protocol import messages as m
from protocol.stamps import to_time
from rig.record.analysis import height_series, odom_series


def odom(t: float, z: float, vz: float = 0.0) -> m.Odometry:
    msg = m.Odometry(header=m.Header(stamp=to_time(round(t * 1e9))))
    msg.pose.pose.position.z = z
    msg.twist.twist.linear.z = vz
    return msg


def test_repeated_calls_give_equal_fresh_arrays_and_a_changed_list_is_read_again() -> None:
    msgs = [odom(0.1 * i, -2.0 + 0.01 * i, 0.1) for i in range(50)]
    first = odom_series(msgs)
    first.values[:, 2] = 99.0  # a caller scribbling on its arrays
    first.t[:] = -1.0
    again = odom_series(msgs)
    assert np.allclose(again.t, 0.1 * np.arange(50))
    assert np.allclose(again.values[:, 2], -2.0 + 0.01 * np.arange(50))
    assert np.allclose(again.values[:, 5], 0.1)
    msgs.append(odom(5.0, -1.0))
    grown = odom_series(msgs)
    assert len(grown.t) == 51 and grown.values[-1, 2] == -1.0
    msgs[-1] = odom(5.0, -0.5)  # replaced in place: same length, another last message
    assert odom_series(msgs).values[-1, 2] == -0.5
    deck = [odom(0.1 * i, 0.0) for i in range(60)]
    assert np.allclose(height_series(msgs, deck).values[:-1, 0], 2.0 - 0.01 * np.arange(50))
    msgs[0] = odom(0.0, -3.0)  # and at the start
    assert odom_series(msgs).values[0, 2] == -3.0
    assert odom_series([]).values.shape == (0, 6)
