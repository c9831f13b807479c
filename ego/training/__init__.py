"""Training of the forecasters, above the runtime: ETH/UCY windows, the LSTM's nn definition, the training
loop and TorchScript export, the constant-velocity fit, scores, evaluation per fold and figures.

The live ego never imports this package (tests/test_runtime_imports.py): it runs the exported files in
ego/models/ through ego/forecast/.
"""
