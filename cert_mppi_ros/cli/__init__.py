"""The ``cert-mppi`` command line. Each subcommand lives in its own module with ``register(subparsers)``.

Convention: ``register`` only builds the argparse parser (cheap imports), and the function it sets as
``func`` imports the heavy modules (torch, cvxpy, rclpy), so ``cert-mppi --help`` stays fast.
"""
