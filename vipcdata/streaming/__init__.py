"""Stage 3, shards -> training batches: pairing, shared-memory transport, loaders for one or many
processes, augmentations, and the reference loader's file-by-file reading for comparison.

Imports the shared modules and stage 2 (the sample format). Public entry points are re-exported
under their stable names: :mod:`vipcdata.loaders`, :mod:`vipcdata.pairs`, :mod:`vipcdata.augment`.
"""
