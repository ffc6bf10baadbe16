"""The shipped policies (``models/`` in the source tree, ``activeface.models`` once installed):
ONNX files with their model cards, as package data (:mod:`activeface.policies`)."""
