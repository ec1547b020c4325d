"""The user interface: the "Photon Gather" tab of the 3D View sidebar."""
