"""Stage 1, meshes -> tree: load or build meshes, render views, cast rays, sample partial and
complete clouds, write a ShapeNet-ViPC tree (`vipc generate`).

Imports only the shared modules (layout, cameras, geometry, images, drawing).
"""
