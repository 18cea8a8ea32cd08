"""Torch -> ONNX export of a trained policy (``export.onnx_export``, torch), its manifest (``export.manifest``)
and the numpy + onnxruntime runtime the service uses (``export.runtime``). Importing this package imports
nothing heavy: torch only loads with ``export.onnx_export``."""
