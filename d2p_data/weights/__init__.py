"""Model weights: the ONNX files the backends run, where they come from, and their cache.

`catalogue` says what each file is and its sources, `cache` resolves, fetches and exports
them (stages and backends call `cache.resolve`, which never downloads). Making and checking
the files (setup, verify, the exporters and the torch networks they export) is
d2p_data/model_setup/, above the backends it runs. "Model" elsewhere in d2p-data means the
COLMAP reconstruction. See docs/models.md."""
