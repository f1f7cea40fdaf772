"""The network as the pipeline sees it, torch-free: a callable from canonical point
batches (and, for descriptor models, per-point descriptors) to the ONNX contract's
outputs.

- ``contract``: ``EngineOutput``, ``NetworkInputs``, ``ModelInfo`` (a model's metadata),
  the ``Engine`` protocol, the ONNX input names and ``run_engine`` (calls any engine
  with the inputs it takes). numpy only.
- ``onnx_engine``: ``OnnxEngine``, one onnxruntime session (plus the optional split
  encoder / head files).

Training's evaluation, the benchmarks and the service all import the engine from here;
nothing in ``model/`` imports ``service``.
"""
