"""Stage 3, shards -> training batches: pairing, shared-memory transport, loaders for one or many
processes, augmentations, and the reference loader's file-by-file reading for comparison.

One job per module: ``shardlist`` (which shards and samples each reader takes), ``segment``
(reading one reader's range of a shard, verified), ``stream`` (the shard stream), ``hdf5_dataset`` (the map-style dataset), ``pairs`` (pairing an object's views),
``collate`` (batches: THE CONTRACT), ``contract`` (transport batches -> the contract),
``transport`` (shared memory slots and their budget), ``loaders`` (the loader factory),
``realism`` (image realism transforms, one module each, and their fused path), ``augment``,
``reference`` (the reference loader), ``sheets`` (contact sheets of pairs), ``wds`` (decoding and
pairing in other libraries' pipelines); the numba kernels
``pair_kernels`` and ``occluder_kernel``.

Imports the shared modules and stage 2 (the sample format). Public entry points are re-exported
under their stable names: :mod:`vipcdata.loaders`, :mod:`vipcdata.pairs`, :mod:`vipcdata.augment`,
:mod:`vipcdata.wds`.
"""
