"""Topics keep the latest stamped value, its age, and wake waiters on publish."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from swarmd.runtime.datums import Detection, RangeSample, VioSample
from swarmd.runtime.state import Topic


def _vio(t: float) -> VioSample:
    return VioSample(t=t, source="test", pos_ned=np.zeros(3), vel_ned=np.zeros(3))


def test_latest_age_and_freshness() -> None:
    topic: Topic[VioSample] = Topic("vio")
    assert topic.latest is None
    assert math.isinf(topic.age(1.0))
    topic.publish(_vio(1.0), received_at=1.01)
    topic.publish(_vio(2.0), received_at=2.02)
    snap = topic.latest
    assert snap is not None
    assert snap.value.t == 2.0 and snap.seq == 2 and snap.received_at == 2.02
    assert topic.age(2.5) == pytest.approx(0.5)
    assert topic.fresh(2.5, max_age_s=0.6) is snap.value
    assert topic.fresh(2.5, max_age_s=0.4) is None


def test_non_finite_stamp_is_rejected() -> None:
    topic: Topic[RangeSample] = Topic("range")
    with pytest.raises(ValueError, match="not finite"):
        topic.publish(RangeSample(float("nan"), "t", 1, 1.0, None), received_at=0.0)
    assert topic.seq == 0


async def test_wait_newer_wakes_on_publish() -> None:
    topic: Topic[VioSample] = Topic("vio")
    waiter = asyncio.create_task(topic.wait_newer(0))
    await asyncio.sleep(0)
    assert not waiter.done()
    topic.publish(_vio(3.0), received_at=3.0)
    snap = await asyncio.wait_for(waiter, 1.0)
    assert snap.value.t == 3.0
    # already newer: returns at once
    assert (await topic.wait_newer(0)).seq == 1


def test_a_detection_is_carried_to_another_time_with_the_relative_velocity() -> None:
    d = Detection(1.00, "camera", 2, np.array([2.0, 0.0, -0.1]), 0.04, n_markers=2)
    later = d.at(1.05, np.array([-1.0, 2.0, 0.0]))  # neighbour closing in North, moving East
    np.testing.assert_allclose(later.rel_pos_ned, [1.95, 0.1, -0.1])
    assert later.t == 1.05 and later.peer == 2 and later.sigma_m == 0.04 and later.n_markers == 2
    assert d.rel_pos_ned.tolist() == [2.0, 0.0, -0.1]  # the original is untouched
