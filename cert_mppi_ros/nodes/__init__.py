"""ROS 2 nodes: the six executables, thin adapters message -> array -> library -> array -> message.

``plant``, ``estimator``, ``controller``, ``certificate_monitor``, ``recorder``, ``exciter`` (drives a real
vehicle over a random reference to record informative data, ``docs/exciter.md``): one module each, with
its ``main()``. The ROS plumbing they share is :mod:`cert_mppi_ros.ros` (QoS, topic names, parameters,
runtime, diagnostics, message conversions, input gating, lifecycle); the tooling around them (launcher,
demo episode, replay, probe, fault injection) is :mod:`cert_mppi_ros.rostools`; what they compute lives
in the ROS-free library (``plants``, ``koopman``, ``certify``, ``control``, ``mppi``, ``neural``).
Topics, messages and conventions are documented in ``docs/ros.md``.
"""
