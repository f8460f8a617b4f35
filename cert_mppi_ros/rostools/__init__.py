"""Tooling around the nodes: the launcher, the demo episode, bag replay, the probe and fault injection."""
