"""Plots (matplotlib, Agg backend). The core returns trajectories; only this package draws them."""
