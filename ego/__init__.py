"""The fusion side: pose registry, transform and fusion, forecaster, and the coop-ego daemon."""

import os

# OpenMP threads that spin while waiting turn a 10 ms forecast into 300-900 ms as soon as another process
# wants the same cores (measured: 2 torch threads beside two busy processes on 2 cores, median 323 ms
# spinning, 10 ms passive). It must be set before torch loads its OpenMP runtime, hence here, on the first
# import of the ego side. An operator's explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
