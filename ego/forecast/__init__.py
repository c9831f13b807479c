"""Trajectory forecasters at run time: 8 observed states {x, y, u, v} -> 12 future Gaussians (mean, 2x2
covariance). The protocol (base), the registry of kinds and its factory (registry), and the kinds
themselves (constant_velocity, lstm_runtime over a TorchScript file); training lives in ego/training/."""
