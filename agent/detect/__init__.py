"""Person detectors: the shared types and the plug-in point (`base`), one module per detector
(`background`, `depth`, `dnn`), the registry that maps `source.detector.kind` to a detector's settings and
factory (`registry`), the plain baseline they are measured against (`naive`) and the benchmark (`bench`)."""
