"""vipcdata: ShapeNet-ViPC-style data, from meshes to training batches.

The subpackages follow the data, and each imports only the shared modules and earlier stages
(enforced by tests/vipcdata/test_shared.py)::

    meshes --generation--> tree --storage--> shards --streaming--> batches

* shared: :mod:`.layout` (tree paths, categories, splits, ``.dat`` pickles), :mod:`.cameras`,
  :mod:`.geometry` (surface sampling, farthest point sampling, ray casting), :mod:`.images`
  (resizing, compositing, depth codes), :mod:`.drawing` (pictures), :mod:`.executors` (local
  processes or Ray).
* :mod:`.generation` (`vipc generate`), :mod:`.storage` (`vipc shard`, `vipc inspect`,
  `vipc preview`), :mod:`.streaming` (loaders, pairing, augmentations).
* Stable public names: :mod:`vipcdata.loaders`, :mod:`vipcdata.pairs`, :mod:`vipcdata.augment`,
  :mod:`vipcdata.wds` (our shards in webdataset, wids and Hugging Face pipelines).
"""
