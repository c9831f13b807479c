"""The ego's view as a Foxglove 3-D scene: the JSON Schemas (schemas.py), the scene of a tick and the stream
that feeds it live and offline (build.py), export-scene (export.py) and a top-down picture (picture.py)."""
