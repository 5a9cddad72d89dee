"""Stage 2, tree -> shards: read trees (ours and the public release), encode samples, write and
check WebDataset shards and HDF5 files (`vipc shard`, `vipc inspect`, `vipc preview`).

One job per module: ``tree`` (reading a tree), ``codec`` (the object sample's fields),
``tar_writer`` / ``tar_reader`` (tar shards out and in), ``manifest`` (the ``<split>.json``
document), ``journal`` (resuming an interrupted run), ``shards`` (`vipc shard`'s orchestration),
``hdf5`` (HDF5 split files), ``fetch`` (opening shards and manifests at any URL, verified),
``remote`` (writing to object storage), ``errors``, ``check`` (`vipc inspect`), ``preview``.

Imports only the shared modules: packing the release needs no rendering stack.
"""
