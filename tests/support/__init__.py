"""Test support, imported by the tests only (never by the add-on, the benchmark or the
demo: what those share with the tests is in ``tools/devkit``). Test modules import their
shared helpers from here, never from one another.

- ``bake_helpers``: settings, selection, the closed room and its lights, file snapshots,
  bakes through ``pipeline.BakeJob`` and reading their result back;
- ``stability_record``: the rows the stability suite records for the README's table;
- ``meshes`` (numpy meshes) and ``trace_scenes`` (a tracer scene over a BVHTree) for the
  engine tests;
- ``gl_tracking``: counting the GL objects a pass creates.

Scene builders (``devkit.scenes``) and the Cycles reference bake (``devkit.cycles_bake``)
live in ``tools/devkit``, shared with the benchmark and the demo.
"""
