"""The Blender ring: moves data between Blender and the engine's numpy arrays
(``scene_data``, ``material``, ``images``), plans and runs a bake (``pipeline``) and wires
it to operators (``bake``, ``unwrap``, ``clear``) and to the batch command (``batch``)."""
