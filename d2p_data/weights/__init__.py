"""Model weights: the ONNX files the backends run, where they come from, and their cache.

`catalogue` says what each file is and its sources, `cache` resolves, fetches and exports
them (stages call `cache.resolve`, which never downloads), `verify` checks a file and runs it
once, `setup` provides every file a kind of scene needs. The exporters (`*_export.py`, with
the torch networks `aliked_net.py`, `lightglue_net.py`) turn package checkpoints into ONNX.
"Model" elsewhere in d2p-data means the COLMAP reconstruction. See docs/models.md."""
