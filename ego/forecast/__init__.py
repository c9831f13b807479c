"""Trajectory forecasters: 8 observed states {x, y, u, v} -> 12 future Gaussians (mean, 2x2 covariance)."""
