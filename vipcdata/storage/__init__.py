"""Stage 2, tree -> shards: read trees (ours and the public release), encode samples, write and
check WebDataset shards and HDF5 files (`vipc shard`, `vipc inspect`, `vipc preview`).

Imports only the shared modules: packing the release needs no rendering stack.
"""
