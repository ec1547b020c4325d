"""The engine: every stage of the bake as numpy arrays in, numpy arrays out; the GL
passes it runs (and their numpy references) live beside it in ``gpu_passes``.

Nothing in this package or in ``gpu_passes`` imports ``bpy``
(``tests/test_extension.py::test_engine_never_imports_bpy`` proves it). The stages, in
the order the data flows (``bake_run`` runs them for one bake, over the adapter's
``SceneDescription``; ``bake_gather`` is its gather stage):

``atlas`` (xatlas packing, UV islands and their seams) -> ``texel_maps`` (surface id
= each texel's owner island, normal, position, area, coverage rasterised in UV space) ->
``validity`` (texels inside or under other geometry) -> ``lights`` + ``photon_tracing``
(CPU photons, cast through ``raycast``: Embree or a BVHTree; the direct term for FULL
lighting) -> ``photon_textures``
(per-texel float64 flux) -> ``surface_gather`` (the default gather: a radius per texel,
across UV seams) or ``gather`` (the paper's fixed-radius GPU filter, loop and blend
forms, plus the numpy reference) -> ``denoise`` (by default: OIDN's lightmap filter on
the ungathered photon map, chart by chart) -> ``noise`` (the bake's own noise estimate) ->
``lightmap`` (E/pi, dilation). ``progressive`` plans the rounds of ``bake_until`` NOISE
and TIME and combines them.

``gl_context`` is the one place that creates the OpenGL context (and reads the
shaders); ``settings`` holds the frozen ``BakeSettings`` and every setting's allowed
values; ``errors`` the one domain error type.
"""
