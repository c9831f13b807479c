"""Shipped forecaster files: TorchScript models (<fold>.pt, default.pt), model cards, CV fits, EVAL tables."""
