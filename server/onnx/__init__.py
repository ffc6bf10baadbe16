"""dlib's two networks (``face_recognition_models``) converted to ONNX and run by ONNX Runtime.

- :mod:`.dlib_layers`: the ``.dat`` stream reader and the layers it yields (plain data);
- :mod:`.dlib_format`: the networks' architecture specs and the reader guided by them;
- :mod:`.export`: ONNX graphs built from those layers;
- :mod:`.pyramid`: the MMOD image pyramid's geometry (shared by export and runtime);
- :mod:`.model_cache`: the converted models in the user cache, checked by sha256;
- :mod:`.preprocess`, :mod:`.decode`, :mod:`.runtime`: dlib's resizing and pyramid tiling, MMOD
  output decoding and NMS, and the embedder and detector sessions.
"""
