"""Public API for reading our shards with other libraries (webdataset, wids, Hugging Face
``datasets``) under its stable name; implemented in :mod:`vipcdata.streaming.wds`."""

from .streaming.wds import decode_sample, object_arrays, pairs, sample_fields

__all__ = ["decode_sample", "object_arrays", "pairs", "sample_fields"]
