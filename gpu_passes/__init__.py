"""The engine: every stage of the bake as numpy arrays in, numpy arrays out.

Nothing in this package imports ``bpy``
(``tests/test_extension.py::test_engine_never_imports_bpy`` proves it). The stages, in
the order the data flows:

``atlas`` (xatlas packing) -> ``texel_maps`` (surface id, normal, position, area,
coverage rasterised in UV space) -> ``lights`` + ``photon_tracing`` (CPU photons with a
BVHTree) -> ``photon_textures`` (per-texel float64 flux) -> ``gather`` (the paper's GPU
filter, loop and blend forms, plus the numpy reference) -> ``lightmap`` (E/pi, dilation).

``gl_context`` is the one place that creates the OpenGL context; ``settings`` holds the
frozen ``BakeSettings``; ``errors`` the one domain error type.
"""
