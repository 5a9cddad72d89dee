"""Stage 2, tree -> shards: read trees (ours and the public release), encode samples, write and
check WebDataset shards and HDF5 files (`vipc shard`, `vipc inspect`, `vipc preview`).

One job per module: ``tree`` (reading a tree); the sample format: ``schema`` (versions, field
names, the key, ``meta.json``'s bounds), ``payloads`` (``.npy`` and PNG bytes), ``sample`` (the
decoded ``ObjectSample``), ``codec`` (an object's fields and back); ``tar_writer`` /
``tar_reader`` (tar shards out and in), ``manifest`` (the ``<split>.json`` document),
``journal`` (resuming an interrupted run), ``shards`` (`vipc shard`'s orchestration), ``hdf5``
(HDF5 split files), ``remote`` (writing to object storage); reading back: ``locations`` (where a
name points, the trust rule for a manifest's shard names), ``read_config`` (``ReadConfig``),
``remote_reader`` (remote bytes with retries), ``mapped_tar`` (local shards memory-mapped),
``hashing`` (sha256 beside the reader), ``cache`` (verified remote shards kept), ``verified``
(local file versions hashed once), ``fetch`` (opening shards and manifests at any URL,
verified); ``errors``, ``check`` (`vipc inspect`), ``preview``.

Imports only the shared modules: packing the release needs no rendering stack.
"""
