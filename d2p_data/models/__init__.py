"""Model files: a registry of what each model is, where it comes from, and a local cache.

`d2p-data models list|fetch|export|verify|import` manage it; stages call `registry.resolve`,
which never downloads (see docs/models.md)."""
