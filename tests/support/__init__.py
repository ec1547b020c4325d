"""Test support, imported by the tests (and ``scenes`` by the demo and benchmark scripts),
never by the add-on. Test modules import their shared helpers from here, never from one
another.

- ``scenes``: bpy scene builders (closed sphere, Cornell box, simple unwrap);
- ``bake_helpers``: settings, selection, the closed room and its lights, file snapshots,
  bakes through ``pipeline.BakeJob`` and reading their result back;
- ``stability_record``: the rows the stability suite records for the README's table;
- ``cycles_bake``: the Cycles reference bake;
- ``meshes`` (numpy meshes) and ``trace_scenes`` (a tracer scene over a BVHTree) for the
  engine tests;
- ``gl_tracking``: counting the GL objects a pass creates.
"""
