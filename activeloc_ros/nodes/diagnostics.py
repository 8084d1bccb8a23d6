"""
The one status publisher of the nodes: one DiagnosticStatus per array on ``diagnostics``.

Every status a node publishes goes through :meth:`StatusPublisher.publish`: hardware_id is
the node's fully qualified name, the array is stamped with the node clock's now, and the
name, message, keys and values are plain strings (enum members of
:mod:`activeloc_ros.nodes.interface` become their values; numbers, numpy scalars included,
plain number text that float() reads back exactly; see
:func:`activeloc_ros.nodes.conversions.make_status`).
"""

from typing import Iterable, Tuple

from activeloc_ros.nodes.conversions import make_diagnostic_array, make_status
from activeloc_ros.nodes.interface import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node


class StatusPublisher:
    """
    Publish a node's statuses on ``diagnostics``.

    :param node: the node; the publisher is created now (creation order is part of when a
        node's endpoints appear in the graph).
    """

    def __init__(self, node: Node):
        self._node = node
        self._publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                                DIAGNOSTICS_QOS)

    def make(self, name: str, level, message: str,
             values: Iterable[Tuple[str, object]] = ()) -> DiagnosticStatus:
        """Return the status (hardware_id = the node's name) without publishing it."""
        return make_status(name, level, message, values,
                           hardware_id=self._node.get_fully_qualified_name())

    def send(self, status: DiagnosticStatus) -> DiagnosticStatus:
        """Publish a status of :meth:`make` in its own DiagnosticArray and return it."""
        self._publisher.publish(make_diagnostic_array(
            [status], self._node.get_clock().now().to_msg()))
        return status

    def publish(self, name: str, level, message: str,
                values: Iterable[Tuple[str, object]] = ()) -> DiagnosticStatus:
        """
        Publish one status in its own DiagnosticArray and return it.

        :param level: DiagnosticStatus.OK/WARN/ERROR/STALE.
        :param values: (key, value) pairs, kept in order.
        """
        return self.send(self.make(name, level, message, values))
