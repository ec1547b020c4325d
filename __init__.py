"""Photon Gather (stub until the add-on lands)."""
