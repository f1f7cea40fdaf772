"""The network as the pipeline sees it, torch-free: a callable from canonical point
batches (and, for descriptor models, per-point descriptors) to the ONNX contract's
outputs.

- ``contract``: ``EngineOutput``, ``NetworkInputs``, the ``Engine`` protocol, the ONNX
  input names and ``run_engine`` (calls any engine with the inputs it takes).
- ``onnx_engine``: ``OnnxEngine``, one onnxruntime session (plus the optional split
  encoder / head files), ``ModelInfo`` read from the model's metadata.

Training's evaluation, the benchmarks and the service all import the engine from here;
nothing in ``model/`` imports ``service``.
"""
