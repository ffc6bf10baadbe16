"""The service's benchmarks (``activeface bench server|load|memory|recognizer|gallery``).

- :mod:`.options`: their options (nothing heavy: the command line is built from them);
- :mod:`.server`, :mod:`.load`, :mod:`.memory`: a real ``activeface server`` process measured
  over HTTP (latency, many clients, resident memory);
- :mod:`.recognizer`: the ONNX backend against dlib-bin;
- :mod:`.gallery` and :mod:`.gallery_data`: the gallery's stores and indexes at up to a million
  synthetic identities.
"""
