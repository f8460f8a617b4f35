"""cert_mppi_ros: certified data-driven models and ICODE-MPPI path tracking for ROS 2.

Layers (the first two never import rclpy):

* numerical core: :mod:`cert_mppi_ros.core`, :mod:`cert_mppi_ros.plants`, and the model, certificate
  and controller packages built on them;
* data and bag I/O: :mod:`cert_mppi_ros.data`;
* ROS 2 nodes: :mod:`cert_mppi_ros.nodes` (thin adapters).
"""

__version__ = "0.1.0"
