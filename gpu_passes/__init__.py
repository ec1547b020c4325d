"""The GPU passes of the engine, each with its numpy reference (and fallback where no
GL context can be made): ``texel_maps`` (surface id, normal, position, area and coverage
rasterised in UV space; ``texel_area`` its exact area per texel), ``surface_gather`` (the
default gather: a radius per texel, across UV seams), ``gather`` (the paper's
fixed-radius filter, loop and blend forms), ``view_gather`` (the specular VIEW gather:
each material's BRDF over the neighbours' reservoir photons, toward the eye) and
``gl_context`` (the one place that creates
the headless OpenGL context and reads the shaders). The CPU stages and the bake that
runs them are in ``engine`` (its ``__init__`` gives the data flow). Never imports
``bpy``.
"""
