"""A motion-capture position source over ROS 1: geometry_msgs/PoseStamped from a topic.

The mocap_optitrack convention is ``/mocap_node/<body>/pose`` (ENU, metres). ``mavros://`` uses
it with ``pose=TOPIC``: the drone's pose then comes from the mocap topic instead of mavros's
local position, and with ``vision=1`` every mocap pose is also forwarded to the autopilot as a
vision position estimate on mavros's ``<ns>/vision_pose/pose``.

Callbacks run on rospy's threads; :class:`MocapSource` hands plain tuples to the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from typing import Any

import rospy

from swarmd import rosmsg

__all__ = ["MocapSource", "yaw_of"]

EnuPose = tuple[float, float, float, float, float]  # x, y, z, yaw (ENU), receive time (s)


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """The yaw (rotation about z, ENU) of a unit quaternion."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


class MocapSource:
    """Subscribes to a PoseStamped topic; calls ``on_pose(x, y, z, yaw)`` on the event loop.

    ``forward_to`` (a topic) republishes each received pose there, stamped now, from the rospy
    thread (mavros's vision_pose plugin reads it).
    """

    def __init__(self, topic: str, on_pose: Callable[[float, float, float, float], None],
                 forward_to: str | None = None) -> None:
        self.topic = topic
        self.forward_to = forward_to
        self._on_pose = on_pose
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sub: Any = None
        self._pub: Any = None
        self.received = 0
        self.forwarded = 0

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        """Register with the master (blocking: call from a worker thread)."""
        self._loop = loop
        cls = rosmsg.message_class("geometry_msgs/PoseStamped")
        if self.forward_to:
            self._pub = rospy.Publisher(self.forward_to, cls, queue_size=10)
        self._sub = rospy.Subscriber(self.topic, cls, self._callback, queue_size=10,
                                     tcp_nodelay=True)

    def close(self) -> None:
        """Unregister (blocking)."""
        self._loop = None
        for h in (self._sub, self._pub):
            if h is not None:
                with contextlib.suppress(Exception):
                    h.unregister()
        self._sub = self._pub = None

    def _callback(self, msg: Any) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        values = (float(p.x), float(p.y), float(p.z), yaw_of(q.x, q.y, q.z, q.w))
        if not all(math.isfinite(v) for v in values):
            return
        pub = self._pub
        if pub is not None:
            with contextlib.suppress(Exception):
                msg.header.stamp = rospy.Time.now()
                pub.publish(msg)
                self.forwarded += 1
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._deliver, values)

    def _deliver(self, values: tuple[float, float, float, float]) -> None:
        self.received += 1
        self._on_pose(*values)
