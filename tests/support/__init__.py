"""Test support that needs ``bpy``: scene builders (``scenes``) and the Cycles reference
baker (``cycles_bake``). Imported by tests and by the demo scripts, never by the add-on."""
