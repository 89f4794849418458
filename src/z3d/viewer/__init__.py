"""``z3d view``: an interactive viser viewer with a virtual camera and the depth Z3D synthesises for it.

Modules (each imports only downward, nothing heavy at import time):

- :mod:`z3d.viewer.conventions`: z3d's OpenCV ``cam_from_world`` <-> viser's node poses.
- :mod:`z3d.viewer.inputs`: the viewer's inputs (a z3d scene directory, or source images + cameras).
- :mod:`z3d.viewer.engine`: predictions off the UI thread, the newest request superseding older ones.
- :mod:`z3d.viewer.panels`: depth / uncertainty images with a colour bar.
- :mod:`z3d.viewer.app`: the viser scene and GUI.
- :mod:`z3d.viewer.control`: the localhost control endpoint (scripted cameras for tests and benchmarks).
- :mod:`z3d.viewer.browser`: headless-Chromium helpers for the browser test and the screenshot.
"""
