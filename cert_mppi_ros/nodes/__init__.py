"""ROS 2 nodes: thin adapters message -> array -> core -> array -> message.

One module per executable (``plant``, ``estimator``, ``controller``, ``certificate_monitor``, ``recorder``);
``conversions`` (messages <-> arrays), ``gate`` (input checks and stamp synchronization, no rclpy),
``params`` (declared parameters with descriptors), ``qos`` (QoS profiles), ``topics`` (names and types),
``diagnostics`` (the ``/diagnostics`` reporter) and ``runtime`` (``main()`` plumbing) support them.
Topics, messages and conventions are documented in ``docs/ros.md``.
"""
